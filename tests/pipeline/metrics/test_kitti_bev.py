"""KITTI BEV AP / AOS (R40 and R11): a hand-derived case where the BEV and 3D matchings differ, and random
scenes against the slow shapely reference run with KITTI's BEV overlap (``bev_box_overlap``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, match_episode, summarize

Scene = Callable[..., tuple[BoxSet, BoxSet]]
_CFG = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6))
_BEV = ("AP-BEV", "AOS-BEV", "AP-BEV-R11", "AOS-BEV-R11")


def _cars(frames: list[int], rows: list[list[float]], scores: list[float] | None = None) -> BoxSet:
    return BoxSet.create(np.array(frames), np.zeros(len(frames), np.int64), np.array(rows), score=scores)


def test_hand_derived_bev_match_where_3d_misses() -> None:
    # Two ground-truth cars 4 x 2 x 1.5 m (z = centre 0), car threshold 0.7, one frame:
    #   a: detection 0.5 m ahead and 0.3 m up, score 0.9. Footprints overlap 3.5 x 2 = 7 of 8 + 8 - 7 = 9:
    #      BEV IoU 7/9 = 0.778 > 0.7 (match). Heights overlap 1.5 - 0.3 = 1.2: 3D intersection 7 x 1.2 = 8.4
    #      of 12 + 12 - 8.4 = 15.6: 3D IoU 0.538 < 0.7 (no match).
    #   b: detection on the box but facing backwards (yaw pi), score 0.8: IoU 1 in both; similarity
    #      (1 + cos pi) / 2 = 0.
    #   c: a false positive far away, score 0.7 (below every threshold, so it never counts).
    # BEV: first-pass TPs a (0.9), b (0.8); with 2 ground truths each is a threshold (recall steps 1/2).
    #   t = 0.9: tp 1, fp 0 -> precision 1, aos 1;  t = 0.8: tp 2, fp 0 -> precision 1, aos (1 + 0) / 2.
    #   Slots 0, 1 = (1, 1), AOS (1, 0.5), the rest 0: AP-BEV = 1/40, AOS-BEV = 0.5/40,
    #   AP-BEV-R11 = AOS-BEV-R11 = 1/11 (slot 0 only).
    # 3D: first-pass TP b only -> one threshold 0.8: a and b admitted, tp 1, fp 1 -> precision 1/2, aos 0.
    #   AP = AOS = 0 (slot 0 is not in R40), AP-R11 = 0.5/11, AOS-R11 = 0.
    gt = _cars([0, 0], [[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]])
    det = _cars([0, 0, 0], [[0.5, 0, 0.3, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, np.pi], [30, 0, 0, 4, 2, 1.5, 0]],
                [0.9, 0.8, 0.7])
    m = match_episode(gt, det, cfg=_CFG)
    full = m.det.slice_id == 0
    assert m.det.kitti_tp[full].tolist() == [False, True, False]
    assert m.det.kitti_bev_tp[full].tolist() == [True, True, False]
    assert m.det.kitti_bev_iou[full][0] == pytest.approx(7 / 9, abs=1e-12)
    assert m.gt.kitti_bev_matched[m.gt.slice_id == 0].tolist() == [True, True]
    s = summarize(m, cfg=_CFG)
    want = {"AP-BEV": 1 / 40, "AOS-BEV": 0.5 / 40, "AP-BEV-R11": 1 / 11, "AOS-BEV-R11": 1 / 11,
            "AP": 0.0, "AOS": 0.0, "AP-R11": 0.5 / 11, "AOS-R11": 0.0}
    for name, value in want.items():
        assert s.value(name, "car") == pytest.approx(value, abs=1e-15), name
        # No pedestrian ground truth: 0 (eval_class), and the class mean halves the car value.
        assert s.value(name, "pedestrian") == 0.0
        assert s.value(name) == pytest.approx(value / 2, abs=1e-15), name


def test_bev_ignores_height_but_not_footprint() -> None:
    # A detection with the ground truth's footprint and zero height: 3D IoU 0 (zero volume), BEV IoU 1.
    # One 1 m to the side of a 4 x 2 box: footprints overlap 4 x 1 = 4 of 12, BEV IoU 1/3 < 0.7: no match.
    gt = _cars([0, 1], [[0, 0, 0, 4, 2, 1.5, 0], [0, 0, 0, 4, 2, 1.5, 0]])
    det = _cars([0, 1], [[0, 0, 0, 4, 2, 0.0, 0], [0, 1, 0, 4, 2, 1.5, 0]], [0.9, 0.8])
    m = match_episode(gt, det, cfg=_CFG)
    full = m.det.slice_id == 0
    assert m.det.kitti_tp[full].tolist() == [False, False]
    assert m.det.kitti_bev_tp[full].tolist() == [True, False]
    assert m.det.kitti_bev_iou[full][0] == 1.0


@pytest.mark.parametrize(
    ("seed", "n_frames", "kwargs"),
    [
        (30, 4, {"noise_m": 0.2, "extent_m": 10.0}),
        (31, 4, {"noise_m": 0.3, "extent_m": 3.0, "n_fp": 6}),  # crowded: thresholds change the matching
        (32, 4, {"noise_m": 0.1, "extent_m": 2.0, "n_objects": 12}),  # very crowded
        (33, 12, {"noise_m": 0.25, "n_objects": 10, "extent_m": 12.0}),  # > 40 cars: get_thresholds thins
        (34, 6, {"noise_m": 0.4, "miss_rate": 0.5, "extent_m": 5.0}),
    ],
    ids=["sparse", "crowded", "very-crowded", "thinned", "misses"],
)
def test_random_scenes_equal_slow_bev_reference(
    scene: Scene, kitti_ref_curves: Callable[..., Any], class_frames: Callable[..., Any], seed: int, n_frames: int,
    kwargs: dict[str, float],
) -> None:
    cfg = MetricsConfig(max_range_m=1e6, distance_bins_m=(0.0, 1e6), kitti_min_overlap={"car": 0.5, "pedestrian": 0.25})
    gt, det = scene(seed, n_frames=n_frames, **kwargs)
    s = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg)
    differs = 0
    for c, name in enumerate(cfg.classes):
        gt_frames, det_frames = class_frames(gt, det, c)
        prec, aos = kitti_ref_curves(gt_frames, det_frames, cfg.kitti_min_overlap[name], metric="bev")
        # R40 as get_mAP_R40, R11 as get_mAP (slots 0, 4, ..., 40).
        want = {"AP-BEV": prec[1:].sum() / 40, "AOS-BEV": aos[1:].sum() / 40,
                "AP-BEV-R11": prec[::4].sum() / 11, "AOS-BEV-R11": aos[::4].sum() / 11}
        for metric, value in want.items():
            assert s.value(metric, name) == pytest.approx(value, abs=1e-12, rel=0), (metric, name)
        differs += s.value("AP-BEV", name) != s.value("AP", name)
        assert want["AP-BEV"] > 0
    # Heights and z differ between the boxes, so the BEV matching is not the 3D one in disguise.
    assert differs


def test_bev_rows_per_bin_and_class_mean(scene: Scene) -> None:
    gt, det = scene(35, n_frames=5, noise_m=0.3, extent_m=40.0)
    cfg = MetricsConfig()
    rows = summarize(match_episode(gt, det, cfg=cfg), cfg=cfg).as_dict()
    bins = {b for (_, _, b) in rows}
    assert len(bins) == 4
    for metric in _BEV:
        for b in bins:
            per_class = [rows[(metric, c, b)] for c in cfg.classes]
            assert rows[(metric, "all", b)] == pytest.approx(np.mean(per_class), abs=1e-15)
