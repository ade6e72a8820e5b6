"""Matching step: per frame and class, ground truth against detections, for both protocols at once.

The output, :class:`Matches`, is the sufficient statistic of every detection metric (STYLE.md §2.3): one row
per detection and one per ground truth, per *evaluation slice* (slice 0 = the whole range ``d < range`` of the
box's class, then one slice per distance bin ``lo <= d < hi``, see :func:`slice_ranges_m`). Boxes are filtered by
slice before matching, as the devkit filters by ``class_range`` (``filter_eval_boxes``); a distance bin is
thus exactly "the devkit run with only the boxes of that bin" (the answer given in nuscenes-devkit#865 and
mmdet3d#1943). :func:`concat_matches`
concatenates the matches of many episodes; :func:`loopgap.pipeline.metrics.summary.summarize` turns any such
concatenation into metrics.

nuScenes protocol (nuscenes-devkit ``eval/detection/algo.py: accumulate``): detections in descending score
(ties: the later detection first, as ``sorted((v, i))[::-1]``), each takes the closest not-yet-taken ground
truth of its frame and class (ties: the first ground truth); a match needs BEV centre distance
``< nusc_dist_th_m`` (strict). TP errors as ``eval/common/utils.py``: ATE = centre distance, ASE = 1 - IoU of
the sizes aligned at a common centre and yaw, AOE = |smallest yaw difference| (period 2 pi), AVE = L2 of the
velocity difference (NaN if either velocity is NaN).

KITTI protocol (``kitti_object_eval_python/eval.py: compute_statistics_jit``, 3D metric): ground-truth
driven; each ground truth, in array order, takes the free detection of its frame and class with the largest
3D IoU ``> min_overlap`` (strict; ties: the first detection). The match depends on the score threshold
(detections below it are ignored) and KITTI reruns it for each of its 41 thresholds. Here the exact
dependence is captured once: per connected component of candidate pairs, the matching is solved for every
distinct score level, and the *change* of the counts (tp, fp, orientation similarity and their
inverse-distance-weighted versions) from one level to the next is stored on the detection that opens the
level. For any threshold t, ``sum(delta[score >= t])`` is exactly KITTI's count at t, for any grouping.
KITTI's first pass (threshold 0, each ground truth takes the highest-scoring candidate) gives the true
positive scores from which the thresholds are chosen (``get_thresholds``).

KITTI BEV metric (the same ``compute_statistics_jit`` with ``bev_box_overlap``): the same matching with the
rotated BEV IoU of the footprints (no z) in place of the 3D IoU, and the same ``min_overlap`` per class; its
columns are the ``kitti_bev_*`` twins of the ``kitti_*`` ones. A pair offset in z or of different heights can
thus match in BEV and not in 3D.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from loopgap._typing import NDArrayAny, NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics._greedy import frame_class_keys
from loopgap.pipeline.metrics._kitti_matching import _kitti_candidates_3d_bev, _kitti_resolve
from loopgap.pipeline.metrics._nusc_matching import _nusc_candidates, _nusc_errors, _nusc_resolve
from loopgap.pipeline.metrics.boxes import BoxSet
from loopgap.pipeline.metrics.names import ALL, bin_label

__all__ = [
    "GT_INDEX_COLUMNS",
    "DetMatches",
    "GtMatches",
    "Matches",
    "concat_matches",
    "id_weight",
    "match_episode",
    "slice_labels",
    "slice_masks",
    "slice_ranges_m",
]


@dataclass(frozen=True)
class DetMatches:
    """One row per detection and evaluation slice (canonical order: slice, frame, input order).

    Attributes:
        slice_id: ``(N,)`` evaluation slice (0 = whole range, k = distance bin k).
        frame_idx: ``(N,)`` frame of the detection.
        class_id: ``(N,)`` class code.
        score: ``(N,)`` confidence.
        dist_m: ``(N,)`` BEV distance to the ego.
        weight: ``(N,)`` inverse-distance weight of the detection itself (used when it is a false positive).
        nusc_tp: ``(N,)`` matched under the nuScenes protocol.
        nusc_gt: ``(N,)`` row of the matched ground truth in :class:`GtMatches` (-1: none).
        nusc_gt_weight: ``(N,)`` inverse-distance weight of the matched ground truth (NaN: none).
        trans_err_m: ``(N,)`` ATE term of the match (NaN: no match).
        scale_err: ``(N,)`` ASE term (NaN: no match).
        orient_err_rad: ``(N,)`` AOE term (NaN: no match).
        vel_err_mps: ``(N,)`` AVE term (NaN: no match or unknown velocity).
        kitti_tp: ``(N,)`` matched under the KITTI protocol with every detection admitted (threshold = min).
        kitti_gt: ``(N,)`` row of that ground truth (-1: none).
        kitti_iou: ``(N,)`` its 3D IoU (NaN: none).
        kitti_pass1_tp: ``(N,)`` true positive of KITTI's first pass (threshold discovery).
        kitti_pass1_gt_weight: ``(N,)`` weight of the first-pass ground truth (NaN: none).
        kitti_d_tp: ``(N,)`` change of the KITTI true-positive count when the threshold reaches this score.
        kitti_d_fp: ``(N,)`` same for false positives.
        kitti_d_sim: ``(N,)`` same for the summed orientation similarity (1 + cos dyaw) / 2.
        kitti_d_tp_w: ``(N,)`` same for the summed weight of the matched ground truths.
        kitti_d_fp_w: ``(N,)`` same for the summed weight of the false positives.
        kitti_bev_tp ... kitti_bev_d_fp_w: the ten ``kitti_*`` columns above for KITTI's BEV metric (matching
            by BEV IoU; ``kitti_bev_iou`` is the BEV IoU of the match).
    """

    slice_id: NDArrayInt
    frame_idx: NDArrayInt
    class_id: NDArrayInt
    score: NDArrayFloat
    dist_m: NDArrayFloat
    weight: NDArrayFloat
    nusc_tp: NDArrayBool
    nusc_gt: NDArrayInt
    nusc_gt_weight: NDArrayFloat
    trans_err_m: NDArrayFloat
    scale_err: NDArrayFloat
    orient_err_rad: NDArrayFloat
    vel_err_mps: NDArrayFloat
    kitti_tp: NDArrayBool
    kitti_gt: NDArrayInt
    kitti_iou: NDArrayFloat
    kitti_pass1_tp: NDArrayBool
    kitti_pass1_gt_weight: NDArrayFloat
    kitti_d_tp: NDArrayFloat
    kitti_d_fp: NDArrayFloat
    kitti_d_sim: NDArrayFloat
    kitti_d_tp_w: NDArrayFloat
    kitti_d_fp_w: NDArrayFloat
    kitti_bev_tp: NDArrayBool
    kitti_bev_gt: NDArrayInt
    kitti_bev_iou: NDArrayFloat
    kitti_bev_pass1_tp: NDArrayBool
    kitti_bev_pass1_gt_weight: NDArrayFloat
    kitti_bev_d_tp: NDArrayFloat
    kitti_bev_d_fp: NDArrayFloat
    kitti_bev_d_sim: NDArrayFloat
    kitti_bev_d_tp_w: NDArrayFloat
    kitti_bev_d_fp_w: NDArrayFloat

    def __len__(self) -> int:
        return int(self.score.shape[0])


@dataclass(frozen=True)
class GtMatches:
    """One row per ground truth and evaluation slice (canonical order: slice, frame, input order).

    Attributes:
        slice_id: ``(M,)`` evaluation slice.
        frame_idx: ``(M,)`` frame.
        class_id: ``(M,)`` class code.
        dist_m: ``(M,)`` BEV distance to the ego.
        weight: ``(M,)`` inverse-distance weight.
        nusc_matched: ``(M,)`` taken by a detection under the nuScenes protocol.
        kitti_matched: ``(M,)`` matched under the KITTI protocol with every detection admitted.
        kitti_bev_matched: ``(M,)`` same under KITTI's BEV metric.
    """

    slice_id: NDArrayInt
    frame_idx: NDArrayInt
    class_id: NDArrayInt
    dist_m: NDArrayFloat
    weight: NDArrayFloat
    nusc_matched: NDArrayBool
    kitti_matched: NDArrayBool
    kitti_bev_matched: NDArrayBool

    def __len__(self) -> int:
        return int(self.dist_m.shape[0])


@dataclass(frozen=True)
class Matches:
    """Matches of one or more episodes: detection rows, ground-truth rows and the slice labels.

    Attributes:
        det: Per-detection rows.
        gt: Per-ground-truth rows.
        slices: Label of each slice id, e.g. ``("all", "0-20m", "20-40m", "40-50m")``.
        classes: Class name of each class code.
    """

    det: DetMatches
    gt: GtMatches
    slices: tuple[str, ...]
    classes: tuple[str, ...]

    def det_columns(self) -> dict[str, NDArrayAny]:
        """The detection rows as ``{column: (N,) array}`` (for a table; see :meth:`from_columns`)."""
        return {f.name: getattr(self.det, f.name) for f in fields(DetMatches)}

    def gt_columns(self) -> dict[str, NDArrayAny]:
        """The ground-truth rows as ``{column: (M,) array}``."""
        return {f.name: getattr(self.gt, f.name) for f in fields(GtMatches)}

    @classmethod
    def from_columns(
        cls,
        det_columns: dict[str, NDArrayAny],
        gt_columns: dict[str, NDArrayAny],
        slices: tuple[str, ...],
        classes: tuple[str, ...],
    ) -> Matches:
        """Rebuild matches from :meth:`det_columns` / :meth:`gt_columns` (e.g. read back from storage).

        Raises:
            ValueError: A missing column or columns of different lengths.
        """
        det_names = [f.name for f in fields(DetMatches)]
        gt_names = [f.name for f in fields(GtMatches)]
        missing = [n for n in det_names if n not in det_columns] + [n for n in gt_names if n not in gt_columns]
        if missing:
            raise ValueError(f"missing match column {missing[0]!r}")
        det = {n: np.asarray(det_columns[n]) for n in det_names}
        gt = {n: np.asarray(gt_columns[n]) for n in gt_names}
        if len({len(v) for v in det.values()}) > 1 or len({len(v) for v in gt.values()}) > 1:
            raise ValueError("match columns must all have the same length")
        return cls(det=DetMatches(**det), gt=GtMatches(**gt), slices=tuple(slices), classes=tuple(classes))


#: The :class:`DetMatches` columns that index a :class:`GtMatches` row (-1: none); re-indexed whenever
#: ground-truth rows are concatenated or subset.
GT_INDEX_COLUMNS = ("nusc_gt", "kitti_gt", "kitti_bev_gt")


def id_weight(dist_m: NDArrayFloat, cfg: MetricsConfig) -> NDArrayFloat:
    """Inverse-distance weight ``1 / max(d, id_min_distance_m) ** id_power``; ``(N,)`` -> ``(N,)``."""
    return 1.0 / np.maximum(np.asarray(dist_m, dtype=np.float64), cfg.id_min_distance_m) ** cfg.id_power


def _bins(cfg: MetricsConfig) -> list[tuple[float, float, bool]]:
    """The distance bins kept: ``(lo, hi, last)`` from the edges, leaving out those that start at or beyond
    every class's range; ``last`` marks the one that ends at each class's range."""
    reach = max(cfg.class_ranges_m)
    edges = cfg.distance_bins_m
    kept = [(lo, hi) for lo, hi in zip(edges[:-1], edges[1:], strict=True) if lo < reach]
    return [(lo, hi, i == len(kept) - 1) for i, (lo, hi) in enumerate(kept)]


def slice_ranges_m(cfg: MetricsConfig) -> NDArrayFloat:
    """``[lo, hi)`` distance range of every slice and class, ``(S, C, 2)`` in ``cfg.classes`` order.

    Slice 0 is the whole range, ``[0, range)``; then one slice per distance bin, ``[lo, min(hi, range))``, where
    the last bin ends at the class's range whatever its nominal edge, so that the bins partition the whole
    range from the first edge on (an object in range is in exactly one bin). A bin beyond a class's range is
    empty for that class: the devkit's ``class_range`` filter applied per bin.
    """
    ranges = np.asarray(cfg.class_ranges_m, dtype=np.float64)
    out = [np.stack([np.zeros_like(ranges), ranges], axis=1)]
    for lo, hi, last in _bins(cfg):
        out.append(np.stack([np.full_like(ranges, lo), ranges if last else np.minimum(hi, ranges)], axis=1))
    return np.stack(out)


def slice_labels(cfg: MetricsConfig) -> tuple[str, ...]:
    """Labels of the slices: ``"all"`` then :func:`~loopgap.pipeline.metrics.names.bin_label` per distance bin
    (the last bin's upper edge is the largest class range: ``"40-50m"`` by default, ``"40m+"`` without limit)."""
    reach = max(cfg.class_ranges_m)
    return (ALL, *(bin_label(lo, reach if last else hi) for lo, hi, last in _bins(cfg)))


def slice_masks(dist_m: NDArrayFloat, class_id: NDArrayInt, cfg: MetricsConfig) -> list[NDArrayBool]:
    """Per slice, which boxes it holds: ``(N,)`` distances and class codes (-1: not evaluated) -> ``S x (N,)``."""
    ranges = slice_ranges_m(cfg)
    known = class_id >= 0
    cls = np.where(known, class_id, 0)
    return [known & (dist_m >= r[cls, 0]) & (dist_m < r[cls, 1]) for r in ranges]


def _in_range(dist_m: NDArrayFloat, class_id: NDArrayInt, cfg: MetricsConfig) -> NDArrayBool:
    """``slice_masks(...)[0]`` alone: the boxes of a known class within its range."""
    ranges = slice_ranges_m(cfg)[0]
    known = class_id >= 0
    cls = np.where(known, class_id, 0)
    in_range: NDArrayBool = known & (dist_m >= ranges[cls, 0]) & (dist_m < ranges[cls, 1])
    return in_range


def concat_matches(parts: Sequence[Matches]) -> Matches:
    """Concatenate matches (of several episodes), keeping their order; ground-truth rows are re-indexed.

    Args:
        parts: Matches computed with the same slices and classes.

    Returns:
        One :class:`Matches` holding every row.

    Raises:
        ValueError: No parts, or parts with different slices or classes.
    """
    if not parts:
        raise ValueError("concat_matches needs at least one Matches")
    slices, classes = parts[0].slices, parts[0].classes
    if any(p.slices != slices or p.classes != classes for p in parts):
        raise ValueError("cannot concatenate matches computed with different slices or classes")
    offsets = np.cumsum([0] + [len(p.gt) for p in parts[:-1]])
    det_cols = {}
    for f in fields(DetMatches):
        cols = []
        for off, p in zip(offsets, parts, strict=True):
            col = getattr(p.det, f.name)
            if f.name in GT_INDEX_COLUMNS:
                col = np.where(col >= 0, col + off, -1)
            cols.append(col)
        det_cols[f.name] = np.concatenate(cols)
    gt_cols = {f.name: np.concatenate([getattr(p.gt, f.name) for p in parts]) for f in fields(GtMatches)}
    return Matches(det=DetMatches(**det_cols), gt=GtMatches(**gt_cols), slices=slices, classes=classes)


def _canonical(boxes: BoxSet, keep: NDArrayBool) -> BoxSet:
    """The kept boxes sorted by frame (stable: input order inside a frame)."""
    in_order = bool((np.diff(boxes.frame_idx) >= 0).all())
    if in_order and keep.all():
        return boxes
    idx = np.flatnonzero(keep)
    return boxes.take(idx if in_order else idx[np.argsort(boxes.frame_idx[idx], kind="stable")])


_Pairs = tuple[NDArrayInt, NDArrayInt, NDArrayFloat]


def _match_slice(
    gt: BoxSet, det: BoxSet, nusc: _Pairs, kitti: _Pairs, kitti_bev: _Pairs, dist: tuple[NDArrayFloat, NDArrayFloat],
    weight: tuple[NDArrayFloat, NDArrayFloat],
) -> tuple[dict[str, NDArrayAny], dict[str, NDArrayAny]]:
    """Both protocols (KITTI's 3D and BEV metrics) on one slice of canonical-order boxes, given its candidate
    pairs and the boxes' ``(gt, det)`` distances and inverse-distance weights."""
    (dist_g, dist_d), (wg, wd) = dist, weight
    nusc_gt = _nusc_resolve(len(gt), det.score, *nusc)
    errors = _nusc_errors(gt, det, nusc_gt)
    kitti_cols = _kitti_resolve(gt, det, *kitti, wg, wd)
    bev_cols = _kitti_resolve(gt, det, *kitti_bev, wg, wd, prefix="kitti_bev_")
    det_cols: dict[str, NDArrayAny] = {
        "frame_idx": det.frame_idx,
        "class_id": det.class_id,
        "score": det.score,
        "dist_m": dist_d,
        "weight": wd,
        "nusc_tp": nusc_gt >= 0,
        "nusc_gt": nusc_gt,
        "nusc_gt_weight": np.where(nusc_gt >= 0, wg[np.maximum(nusc_gt, 0)] if len(gt) else np.nan, np.nan),
        **errors,
        **kitti_cols,
        **bev_cols,
    }
    nusc_matched = np.zeros(len(gt), dtype=bool)
    nusc_matched[nusc_gt[nusc_gt >= 0]] = True
    kitti_gt = np.asarray(kitti_cols["kitti_gt"], dtype=np.int64)
    kitti_matched = np.zeros(len(gt), dtype=bool)
    kitti_matched[kitti_gt[kitti_gt >= 0]] = True
    bev_gt = np.asarray(bev_cols["kitti_bev_gt"], dtype=np.int64)
    bev_matched = np.zeros(len(gt), dtype=bool)
    bev_matched[bev_gt[bev_gt >= 0]] = True
    gt_cols: dict[str, NDArrayAny] = {
        "frame_idx": gt.frame_idx,
        "class_id": gt.class_id,
        "dist_m": dist_g,
        "weight": wg,
        "nusc_matched": nusc_matched,
        "kitti_matched": kitti_matched,
        "kitti_bev_matched": bev_matched,
    }
    return det_cols, gt_cols


def _restrict(pairs: _Pairs, in_gt: NDArrayBool, in_det: NDArrayBool) -> _Pairs:
    """The candidate pairs with both boxes in a slice, re-indexed to the slice's boxes."""
    gi, di, value = pairs
    keep = np.flatnonzero(in_gt.take(gi) & in_det.take(di))
    gt_local = np.cumsum(in_gt) - 1
    det_local = np.cumsum(in_det) - 1
    return gt_local.take(gi.take(keep)), det_local.take(di.take(keep)), value.take(keep)


def match_episode(gt: BoxSet, det: BoxSet, *, cfg: MetricsConfig) -> Matches:
    """Match the detections of one episode against its ground truth, for every slice and both protocols.

    Args:
        gt: Ground-truth boxes of every frame of the episode.
        det: Detections of every frame of the episode.
        cfg: Metrics configuration (range, bins, classes, thresholds, inverse-distance weights).

    Returns:
        The per-detection and per-ground-truth rows of every slice (see :class:`DetMatches`).

    Raises:
        ValueError: A class code outside ``cfg.classes`` (other than -1).
    """
    n_cls = len(cfg.classes)
    for name, boxes in (("gt", gt), ("det", det)):
        bad = (boxes.class_id < -1) | (boxes.class_id >= n_cls)
        if bad.any():
            raise ValueError(f"{name}: class code {int(boxes.class_id[bad][0])} outside 0..{n_cls - 1} (or -1)")
    det_parts, gt_parts = [], []
    gt_offset = 0
    # Candidates are found once on the whole range; every bin is a subset of it (bins are capped at the range).
    g_all = _canonical(gt, _in_range(gt.dist_m, gt.class_id, cfg))
    d_all = _canonical(det, _in_range(det.dist_m, det.class_id, cfg))
    # The distances and weights of the kept boxes, once: every slice takes its part of them.
    dist_g, dist_d = g_all.dist_m, d_all.dist_m
    wg_all, wd_all = id_weight(dist_g, cfg), id_weight(dist_d, cfg)
    keys_gt, keys_det = frame_class_keys(g_all.frame_idx, g_all.class_id, d_all.frame_idx, d_all.class_id, n_cls)
    nusc_all = _nusc_candidates(g_all, d_all, keys_gt, keys_det, cfg)
    kitti_all, bev_all = _kitti_candidates_3d_bev(g_all, d_all, keys_gt, keys_det, cfg)
    in_gt = slice_masks(dist_g, g_all.class_id, cfg)
    in_det = slice_masks(dist_d, d_all.class_id, cfg)
    for sid, (in_g, in_d) in enumerate(zip(in_gt, in_det, strict=True)):
        whole = sid == 0 and bool(in_g.all()) and bool(in_d.all())  # slice 0 holds every kept box
        i_g, i_d = np.flatnonzero(in_g), np.flatnonzero(in_d)
        g, d = (g_all, d_all) if whole else (g_all.take(i_g), d_all.take(i_d))
        nusc = nusc_all if whole else _restrict(nusc_all, in_g, in_d)
        kitti = kitti_all if whole else _restrict(kitti_all, in_g, in_d)
        kitti_bev = bev_all if whole else _restrict(bev_all, in_g, in_d)
        dist = (dist_g, dist_d) if whole else (dist_g.take(i_g), dist_d.take(i_d))
        weight = (wg_all, wd_all) if whole else (wg_all.take(i_g), wd_all.take(i_d))
        det_cols, gt_cols = _match_slice(g, d, nusc, kitti, kitti_bev, dist, weight)
        for key in GT_INDEX_COLUMNS:
            det_cols[key] = np.where(det_cols[key] >= 0, det_cols[key] + gt_offset, -1)
        det_cols["slice_id"] = np.full(len(d), sid, dtype=np.int64)
        gt_cols["slice_id"] = np.full(len(g), sid, dtype=np.int64)
        det_parts.append(det_cols)
        gt_parts.append(gt_cols)
        gt_offset += len(g)
    det_m = DetMatches(**{f.name: np.concatenate([p[f.name] for p in det_parts]) for f in fields(DetMatches)})
    gt_m = GtMatches(**{f.name: np.concatenate([p[f.name] for p in gt_parts]) for f in fields(GtMatches)})
    return Matches(det=det_m, gt=gt_m, slices=slice_labels(cfg), classes=tuple(cfg.classes))
