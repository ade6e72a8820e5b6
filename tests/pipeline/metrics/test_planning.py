"""ADE / FDE between the plan given perception and the plan given ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from loopgap.pipeline.metrics import MaskedResult, displacement_errors, episode_mean


def test_hand_derived() -> None:
    # Frame 0: waypoint errors 0 and 5 (a 3-4-5 triangle) -> ADE 2.5, FDE 5.
    # Frame 1: errors 1 and 1 -> ADE 1, FDE 1. Episode: ADE (2.5 + 1) / 2 = 1.75, FDE (5 + 1) / 2 = 3.
    plan = np.array([[[0.0, 0.0], [3.0, 4.0]], [[1.0, 0.0], [2.0, 1.0]]])
    plan_gt = np.array([[[0.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [2.0, 0.0]]])
    ade, fde = displacement_errors(plan, plan_gt)
    np.testing.assert_allclose(ade.value, [2.5, 1.0])
    np.testing.assert_allclose(fde.value, [5.0, 1.0])
    assert float(episode_mean(ade).value) == pytest.approx(1.75)
    assert float(episode_mean(fde).value) == pytest.approx(3.0)


def test_invalid_frames_are_masked_not_zero() -> None:
    # Frame 1 has no perception plan (invalid) and frame 2 a NaN waypoint: only frame 0 (ADE 2.5) counts.
    plan = np.array([[[0.0, 0.0], [3.0, 4.0]], [[0.0, 0.0], [0.0, 0.0]], [[np.nan, 0.0], [1.0, 1.0]]])
    plan_gt = np.zeros((3, 2, 2))
    ade, fde = displacement_errors(plan, plan_gt, np.array([True, False, True]))
    assert ade.valid.tolist() == [True, False, False]
    assert np.isnan(ade.value[1:]).all()
    assert float(episode_mean(ade).value) == pytest.approx(2.5)
    assert float(episode_mean(fde).value) == pytest.approx(5.0)


def test_no_valid_frame_gives_invalid_episode() -> None:
    ade, _ = displacement_errors(np.zeros((2, 3, 2)), np.ones((2, 3, 2)), np.array([False, False]))
    mean = episode_mean(ade)
    assert not bool(mean.valid)
    assert np.isnan(float(mean.value))
    empty, _ = displacement_errors(np.zeros((0, 3, 2)), np.zeros((0, 3, 2)))
    assert not bool(episode_mean(empty).valid)


@pytest.mark.parametrize("n_frames", [1, 3, 7])
@pytest.mark.parametrize("n_waypoints", [1, 4])
def test_identical_plans_give_zero(n_frames: int, n_waypoints: int) -> None:
    plan = np.random.default_rng(n_frames * 10 + n_waypoints).normal(size=(n_frames, n_waypoints, 2))
    ade, fde = displacement_errors(plan, plan.copy())
    assert ade.value.shape == fde.value.shape == (n_frames,)
    np.testing.assert_array_equal(ade.value, 0.0)
    np.testing.assert_array_equal(fde.value, 0.0)


def test_constant_offset_gives_offset() -> None:
    # Every waypoint shifted by (0.3, 0.4): error 0.5 everywhere.
    plan = np.random.default_rng(0).normal(size=(5, 4, 2))
    ade, fde = displacement_errors(plan + np.array([0.3, 0.4]), plan)
    np.testing.assert_allclose(ade.value, 0.5)
    np.testing.assert_allclose(fde.value, 0.5)


def test_malformed_input_raises() -> None:
    with pytest.raises(ValueError, match="shape"):
        displacement_errors(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="shape"):
        displacement_errors(np.zeros((2, 3, 2)), np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match="waypoint"):
        displacement_errors(np.zeros((2, 0, 2)), np.zeros((2, 0, 2)))
    with pytest.raises(ValueError, match="valid"):
        displacement_errors(np.zeros((2, 3, 2)), np.zeros((2, 3, 2)), np.array([True]))


def test_masked_result_validates() -> None:
    with pytest.raises(ValueError, match="shape"):
        MaskedResult(value=np.zeros(2), valid=np.zeros(3, dtype=bool))
    with pytest.raises(ValueError, match="boolean"):
        MaskedResult(value=np.zeros(2), valid=np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        MaskedResult(value=np.array([np.nan]), valid=np.array([True]))
