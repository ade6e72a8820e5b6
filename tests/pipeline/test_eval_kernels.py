"""``loopgap eval``'s fast paths equal the straightforward computation bit for bit.

* ``_nusc_candidates_dense`` finds the pairs ``_nusc_candidates`` finds, with the same distances;
* ``_nusc_resolve_subsets`` (every slice and threshold from one set of components, ``like`` reusing an
  earlier subset's matches) equals ``_nusc_resolve`` run on each subset's candidates alone;
* ``devkit_metrics`` (one candidate search, one sort, the thresholds' curves from one gather) equals the
  per-slice, per-threshold, per-class loop it replaced: each slice matched afresh with ``_nusc_resolve`` and
  every value from ``nusc_ap_and_errors``.

The scenes are crowded (boxes 0.2-1.5 m apart, so that components hold several detections and ground truths
and the greedy order matters), with tied scores and boxes across the distance-bin edges.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from loopgap.config import MetricsConfig
from loopgap.pipeline.eval.engine import ALL_GROUPS, TP_METRICS, Prepared, devkit_metrics
from loopgap.pipeline.metrics import BoxSet
from loopgap.pipeline.metrics._greedy import frame_class_keys
from loopgap.pipeline.metrics._nusc_matching import (
    _nusc_candidates,
    _nusc_candidates_dense,
    _nusc_errors,
    _nusc_resolve,
    _nusc_resolve_subsets,
)
from loopgap.pipeline.metrics.matching import slice_labels, slice_masks
from loopgap.pipeline.metrics.nuscenes import nusc_ap_and_errors


def crowded(seed: int, frames: int = 60, per_frame: int = 14) -> tuple[BoxSet, BoxSet]:
    rng = np.random.default_rng(seed)
    n = frames * per_frame
    frame = np.repeat(np.arange(frames), per_frame)
    cls = rng.integers(0, 2, n)
    # Clusters straddling the 20 m and 40 m bin edges: many boxes within a few metres of each other.
    centre = rng.choice([19.5, 20.5, 39.8, 45.0, 8.0], n)
    xy = np.c_[centre + rng.normal(0, 0.8, n), rng.normal(0, 0.8, n)]
    size = np.where(cls[:, None] == 0, [4.5, 1.9, 1.6], [0.7, 0.7, 1.8]) * rng.uniform(0.8, 1.2, (n, 3))
    boxes = np.c_[xy, np.zeros(n), size, rng.uniform(-np.pi, np.pi, n)]
    gt = BoxSet.create(frame, cls, boxes, rng.normal(0, 2, (n, 2)))
    k = int(n * 1.3)
    src = rng.integers(0, n, k)
    det_boxes = boxes[src].copy()
    det_boxes[:, :2] += rng.normal(0, 0.9, (k, 2))
    det_boxes[:, 6] += rng.normal(0, 0.3, k)
    order = np.argsort(frame[src], kind="stable")
    det = BoxSet.create(frame[src][order], cls[src][order], det_boxes[order], rng.normal(0, 2, (k, 2)),
                        np.round(rng.random(k), 1))  # tied scores
    return gt, det


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("th", [0.5, 4.0, 1e6])  # 1e6: one cell per key, 4 m: the eval's search
def test_dense_candidates_equal_the_strip_search(seed: int, th: float) -> None:
    gt, det = crowded(seed)
    kg, kd = frame_class_keys(gt.frame_idx, gt.class_id, det.frame_idx, det.class_id, 2)
    want = _nusc_candidates(gt, det, kg, kd, replace(MetricsConfig(), nusc_dist_th_m=th))
    got = _nusc_candidates_dense(gt, det, kg, kd, th)
    a, b = np.lexsort((want[1], want[0])), np.lexsort((got[1], got[0]))
    assert len(want[0]) > 200
    for w, g in zip(want, got, strict=True):
        np.testing.assert_array_equal(g[b], w[a])
    empty = _nusc_candidates_dense(gt.take(np.zeros(0, dtype=np.int64)), det, kg[:0], kd, th)
    assert all(len(x) == 0 for x in empty)


@pytest.mark.parametrize("seed", range(4))
def test_subsets_equal_resolving_each_subset_alone(seed: int) -> None:
    gt, det = crowded(seed)
    kg, kd = frame_class_keys(gt.frame_idx, gt.class_id, det.frame_idx, det.class_id, 2)
    cgi, cdi, cdist = _nusc_candidates(gt, det, kg, kd, replace(MetricsConfig(), nusc_dist_th_m=4.0))
    rng = np.random.default_rng(seed)
    bins_g, bins_d = rng.integers(0, 3, len(gt)), rng.integers(0, 3, len(det))
    same_bin = bins_g[cgi] == bins_d[cdi]
    subsets, like = [], []
    for th in (0.5, 1.0, 2.0, 4.0):
        subsets += [cdist < th, (cdist < th) & same_bin, (cdist < th) & (rng.random(len(cdist)) < 0.7)]
        like += [None, len(subsets) - 3, len(subsets) - 3]
    got = _nusc_resolve_subsets(len(gt), det.score, cgi, cdi, cdist, subsets, like)
    contested = 0
    for k, keep in enumerate(subsets):
        want = _nusc_resolve(len(gt), det.score, cgi[keep], cdi[keep], cdist[keep])
        np.testing.assert_array_equal(got[k], want)
        contested += int((np.bincount(cdi[keep], minlength=len(det)) > 1).sum())
    assert contested > 500  # the scenes exercise the greedy order, not only whole-component pairs


def _reference(prep: Prepared, cfg: MetricsConfig, dist_ths: tuple[float, ...], dist_th_tp: float) -> dict:
    """The per-slice loop: each slice matched afresh at each threshold, every value from nusc_ap_and_errors."""
    out = {}
    labels = slice_labels(cfg)
    for sid, (in_g, in_d) in enumerate(zip(slice_masks(prep.gt.dist_m, prep.gt.class_id, cfg),
                                           slice_masks(prep.det.dist_m, prep.det.class_id, cfg), strict=True)):
        g, d = prep.gt.take(in_g), prep.det.take(in_d)
        kg, kd = frame_class_keys(g.frame_idx, g.class_id, d.frame_idx, d.class_id, len(prep.classes))
        block: dict = {"label_aps": {c: {} for c in prep.classes}, "label_tp_errors": {}}
        for th in dist_ths:
            matched = _nusc_resolve(len(g), d.score, *_nusc_candidates(g, d, kg, kd, replace(cfg, nusc_dist_th_m=th)))
            e = _nusc_errors(g, d, matched)
            errors = np.stack([e["trans_err_m"], e["scale_err"], e["orient_err_rad"], e["vel_err_mps"]])
            for c, cname in enumerate(prep.classes):
                ds = d.class_id == c
                r = nusc_ap_and_errors(d.score[ds], matched[ds] >= 0, errors[:, ds], float((g.class_id == c).sum()),
                                       min_recall=cfg.nusc_min_recall, min_precision=cfg.nusc_min_precision)
                block["label_aps"][cname][th] = r.ap
                if th == dist_th_tp:
                    block["label_tp_errors"][cname] = {
                        **dict(zip(TP_METRICS[:4], (r.errors[t] for t in ("ATE", "ASE", "AOE", "AVE")), strict=True)),
                        "attr_err": 1.0}
        out[(ALL_GROUPS, labels[sid])] = block
    return out


@pytest.mark.parametrize("seed", range(3))
def test_devkit_metrics_equal_the_per_slice_loop(seed: int) -> None:
    gt, det = crowded(seed)
    classes = ("car", "pedestrian")
    cfg = replace(MetricsConfig(), classes=classes, class_aliases={c: c for c in classes}, max_range_m=50.0)
    n_frames = int(gt.frame_idx.max()) + 1
    prep = Prepared(gt=gt, det=det, gt_attribute=np.full(len(gt), "", dtype=object),
                    det_attribute=np.full(len(det), "", dtype=object), frame_group=np.zeros(n_frames, dtype=np.int64),
                    groups=(), classes=classes)
    got = devkit_metrics(prep, cfg, dist_ths=(0.5, 1.0, 2.0, 4.0), dist_th_tp=2.0)
    want = _reference(prep, cfg, (0.5, 1.0, 2.0, 4.0), 2.0)
    assert list(got) == list(want)
    for key in want:
        assert got[key]["label_aps"] == want[key]["label_aps"], key  # exact
        assert got[key]["label_tp_errors"] == want[key]["label_tp_errors"], key
    assert 0.05 < want[(ALL_GROUPS, "all")]["label_aps"]["car"][1.0] < 0.95
