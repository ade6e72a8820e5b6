"""Kernel input: BoxSet validation and class encoding."""

from __future__ import annotations

import numpy as np
import pytest

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, encode_classes


def test_encode_classes_maps_carla_names() -> None:
    codes = encode_classes(["car", "vehicle", "Walker", "pedestrian", "traffic_light", "vehicle"], MetricsConfig())
    assert codes.tolist() == [0, 0, 1, 1, -1, 0]
    assert encode_classes([], MetricsConfig()).tolist() == []


def test_encode_classes_follows_config_order() -> None:
    cfg = MetricsConfig(classes=("pedestrian", "car"), kitti_min_overlap={"car": 0.7, "pedestrian": 0.5})
    assert encode_classes(["car", "walker"], cfg).tolist() == [1, 0]


def test_boxset_defaults_and_distance() -> None:
    b = BoxSet.create(
        np.array([0, 1]), np.array([0, 1]), np.array([[3.0, 4.0, 0, 1, 1, 1, 0], [0, -2.0, 0, 1, 1, 1, 0]])
    )
    np.testing.assert_array_equal(b.score, [1.0, 1.0])
    assert np.isnan(b.velocity_mps).all()
    # (3, 4) -> 5 m; (0, -2) -> 2 m.
    np.testing.assert_allclose(b.dist_m, [5.0, 2.0])
    assert len(b.take(np.array([True, False]))) == 1
    assert len(BoxSet.empty()) == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"boxes": np.zeros((2, 6))}, "shape"),
        ({"frame_idx": np.zeros(3, np.int64)}, "shape"),
        ({"frame_idx": np.zeros(2)}, "integer"),
        ({"boxes": np.full((2, 7), np.nan)}, "finite"),
        ({"boxes": -np.ones((2, 7))}, ">= 0"),
        ({"velocity_mps": np.zeros((2, 3))}, "velocity"),
        ({"score": np.array([0.5, np.inf])}, "finite"),
    ],
    ids=["box-shape", "frame-shape", "frame-dtype", "nan-box", "negative-size", "velocity-shape", "inf-score"],
)
def test_boxset_rejects_malformed_input(kwargs: dict[str, np.ndarray], match: str) -> None:
    args = {"frame_idx": np.zeros(2, np.int64), "class_id": np.zeros(2, np.int64), "boxes": np.ones((2, 7))}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        BoxSet.create(**args)
