"""KITTI matching of one evaluation slice, solved once for every score threshold.

``kitti_object_eval_python/eval.py: compute_statistics_jit``, 3D metric (and BEV metric, the same with the
rotated BEV IoU of the footprints): ground-truth driven; each ground truth, in array order, takes the free
detection of its frame and class with the largest IoU ``> min_overlap`` (strict; ties: the first detection).
Both metrics use the class's one ``kitti_min_overlap``, as KITTI's default ``min_overlaps`` has the same row
for its bev and 3d metrics. The match depends on the score threshold, so per
connected component of candidate pairs it is solved for every distinct score level and the *change* of the
counts from one level to the next is stored on the detection that opens the level (see
:mod:`loopgap.pipeline.metrics.matching`). :func:`~loopgap.pipeline.metrics.matching.match_episode` is the
entry.
"""

from __future__ import annotations

import numpy as np

from loopgap._typing import NDArrayAny, NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.geometry import _bev_iou3d_pairs_unchecked
from loopgap.pipeline.metrics._greedy import components, greedy_rounds, near_pairs, rank_within, trivial_pairs
from loopgap.pipeline.metrics.boxes import BoxSet


def _kitti_candidates(
    gt: BoxSet, det: BoxSet, keys_gt: NDArrayInt, keys_det: NDArrayInt, cfg: MetricsConfig
) -> tuple[NDArrayInt, NDArrayInt, NDArrayFloat]:
    """Same frame and class, 3D IoU ``> kitti_min_overlap`` of the class: ``(P,)`` gt, det, IoU."""
    return _kitti_candidates_3d_bev(gt, det, keys_gt, keys_det, cfg)[0]


def _kitti_candidates_3d_bev(
    gt: BoxSet, det: BoxSet, keys_gt: NDArrayInt, keys_det: NDArrayInt, cfg: MetricsConfig
) -> tuple[tuple[NDArrayInt, NDArrayInt, NDArrayFloat], tuple[NDArrayInt, NDArrayInt, NDArrayFloat]]:
    """The candidates of the 3D metric and of the BEV metric (BEV IoU ``> kitti_min_overlap``), both in the
    same pair order: ``((gt, det, IoU), (gt, det, BEV IoU))``. One BEV intersection per near pair serves both."""
    if len(gt) == 0 or len(det) == 0:
        empty = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        return empty, empty
    thr_of_class = np.array([cfg.kitti_min_overlap[c] for c in cfg.classes])
    rg = 0.5 * np.hypot(gt.boxes[:, 3], gt.boxes[:, 4])
    rd = 0.5 * np.hypot(det.boxes[:, 3], det.boxes[:, 4])
    # Overlapping boxes have centres closer than the sum of their circumradii.
    radius = float(rg.max() + rd.max()) * (1 + 1e-9) + 1e-9
    # Contiguous copies: gathers from them are much faster than from the strided box columns.
    xg, yg = np.ascontiguousarray(gt.boxes[:, 0]), np.ascontiguousarray(gt.boxes[:, 1])
    xd, yd = np.ascontiguousarray(det.boxes[:, 0]), np.ascontiguousarray(det.boxes[:, 1])
    gi, di = near_pairs(keys_gt, xg, keys_det, xd, radius)
    # np.take and one flatnonzero per mask: boolean masks and fancy row indexing are 2-4x slower.
    dx = xg.take(gi) - xd.take(di)
    dy = yg.take(gi) - yd.take(di)
    reach = (rg.take(gi) + rd.take(di)) * (1 + 1e-9) + 1e-9
    near = np.flatnonzero(dx * dx + dy * dy <= reach * reach)
    gi, di = gi.take(near), di.take(near)
    a, b = gt.boxes.take(gi, axis=0), det.boxes.take(di, axis=0)
    thr = thr_of_class.take(det.class_id.take(di))
    # The exact intersection is most of the matching's cost; about half the near pairs of a scene cannot
    # reach the overlap, which a bound at a tenth of that cost shows. The others keep their order and values.
    may = _may_reach(a, b, thr)
    if not may.all():
        keep = np.flatnonzero(may)
        gi, di, a, b, thr = gi.take(keep), di.take(keep), a.take(keep, axis=0), b.take(keep, axis=0), thr.take(keep)
    bev, iou = _bev_iou3d_pairs_unchecked(a, b)
    cand, cand_bev = np.flatnonzero(iou > thr), np.flatnonzero(bev > thr)
    return ((gi.take(cand), di.take(cand), iou.take(cand)),
            (gi.take(cand_bev), di.take(cand_bev), bev.take(cand_bev)))


#: Slack of :func:`_may_reach` on the IoU: far above the error of the computed intersection (~1e-11 of the
#: area), so that no pair whose computed IoU exceeds the threshold is ever dropped.
_REACH_SLACK = 1e-6


def _may_reach(a: NDArrayFloat, b: NDArrayFloat, thr: NDArrayFloat) -> NDArrayBool:
    """``(P,)`` whether the BEV or the 3D IoU of aligned ``(P, 7)`` box pairs can exceed ``thr``.

    An upper bound of the BEV intersection: ``a``'s bounding rectangle in ``b``'s frame clipped by ``b`` (``a``
    lies inside the rectangle), and the smaller footprint. The BEV IoU increases with the intersection, and the
    3D IoU never exceeds it (with height overlap ``h <= min(h_a, h_b)``, the 3D union is at least ``h`` times
    the BEV union while the 3D intersection is ``h`` times the BEV one), so a pair whose bound stays below
    ``thr - _REACH_SLACK`` is no candidate of either metric. (The same bound from ``b`` in ``a``'s frame as
    well keeps 1-2 % fewer pairs of a scene for twice the cost.)
    """
    dyaw = a[:, 6] - b[:, 6]
    c, s = np.abs(np.cos(dyaw)), np.abs(np.sin(dyaw))
    dx, dy = a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]
    cb, sb = np.cos(b[:, 6]), np.sin(b[:, 6])
    ox, oy = cb * dx + sb * dy, cb * dy - sb * dx  # a's centre in b's frame
    ex, ey = 0.5 * (c * a[:, 3] + s * a[:, 4]), 0.5 * (s * a[:, 3] + c * a[:, 4])
    hl, hw = 0.5 * b[:, 3], 0.5 * b[:, 4]
    ix = np.maximum(np.minimum(ox + ex, hl) - np.maximum(ox - ex, -hl), 0.0)
    iy = np.maximum(np.minimum(oy + ey, hw) - np.maximum(oy - ey, -hw), 0.0)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    inter = np.minimum(np.minimum(area_a, area_b), ix * iy)
    with np.errstate(divide="ignore", invalid="ignore"):
        bev = inter / (area_a + area_b - inter)
    # An empty union (NaN: two zero footprints) keeps the pair: the exact IoU decides.
    may: NDArrayBool = ~(bev < thr - _REACH_SLACK)
    return may


def _kitti_match(
    gt: BoxSet,
    det: BoxSet,
    keys_gt: NDArrayInt,
    keys_det: NDArrayInt,
    wg: NDArrayFloat,
    wd: NDArrayFloat,
    cfg: MetricsConfig,
) -> dict[str, NDArrayFloat | NDArrayInt | NDArrayBool]:
    """KITTI matching of one slice: first pass, lowest-threshold match and per-level count deltas."""
    return _kitti_resolve(gt, det, *_kitti_candidates(gt, det, keys_gt, keys_det, cfg), wg, wd)


def _kitti_resolve(
    gt: BoxSet,
    det: BoxSet,
    kgi: NDArrayInt,
    kdi: NDArrayInt,
    kiou: NDArrayFloat,
    wg: NDArrayFloat,
    wd: NDArrayFloat,
    *,
    prefix: str = "kitti_",
) -> dict[str, NDArrayFloat | NDArrayInt | NDArrayBool]:
    """KITTI matching given the candidates (3D or BEV); the columns' names start with ``prefix`` instead of
    ``kitti_`` (``kitti_bev_`` for the BEV metric)."""
    n_gt, n_det = len(gt), len(det)
    out: dict[str, NDArrayFloat | NDArrayInt | NDArrayBool] = {
        "kitti_tp": np.zeros(n_det, dtype=bool),
        "kitti_gt": np.full(n_det, -1, dtype=np.int64),
        "kitti_iou": np.full(n_det, np.nan),
        "kitti_pass1_tp": np.zeros(n_det, dtype=bool),
        "kitti_pass1_gt_weight": np.full(n_det, np.nan),
        # Defaults = a detection with no candidate: a false positive from its own score down.
        "kitti_d_tp": np.zeros(n_det),
        "kitti_d_fp": np.ones(n_det),
        "kitti_d_sim": np.zeros(n_det),
        "kitti_d_tp_w": np.zeros(n_det),
        "kitti_d_fp_w": wd.copy(),
    }
    if len(kgi) == 0:
        return _prefixed(out, prefix)
    sim = (1.0 + np.cos(gt.boxes[kgi, 6] - det.boxes[kdi, 6])) / 2.0

    # A pair that is a whole component: a true positive at every threshold up to the detection's score.
    triv = trivial_pairs(kgi, kdi, n_gt, n_det)
    tg, td = kgi[triv], kdi[triv]
    for name in ("kitti_tp", "kitti_pass1_tp"):
        np.asarray(out[name])[td] = True
    np.asarray(out["kitti_gt"])[td] = tg
    np.asarray(out["kitti_iou"])[td] = kiou[triv]
    np.asarray(out["kitti_pass1_gt_weight"])[td] = wg[tg]
    np.asarray(out["kitti_d_tp"])[td] = 1.0
    np.asarray(out["kitti_d_fp"])[td] = 0.0
    np.asarray(out["kitti_d_sim"])[td] = sim[triv]
    np.asarray(out["kitti_d_tp_w"])[td] = wg[tg]
    np.asarray(out["kitti_d_fp_w"])[td] = 0.0

    rest = ~triv
    if rest.any():
        ug, lg = np.unique(kgi[rest], return_inverse=True)
        ud, ld = np.unique(kdi[rest], return_inverse=True)
        local = _kitti_components(
            lg.reshape(-1), ld.reshape(-1), kiou[rest], sim[rest], det.score[ud], wg[ug], wd[ud], len(ug), len(ud)
        )
        for name, col in local.items():
            arr = np.asarray(out[name])
            if name == "kitti_gt":
                arr[ud] = np.where(col >= 0, ug[np.maximum(col, 0)], -1)
            else:
                arr[ud] = col
    return _prefixed(out, prefix)


def _prefixed(cols: dict[str, NDArrayFloat | NDArrayInt | NDArrayBool], prefix: str
              ) -> dict[str, NDArrayFloat | NDArrayInt | NDArrayBool]:
    """The columns renamed from ``kitti_*`` to ``prefix*``."""
    if prefix == "kitti_":
        return cols
    return {prefix + k.removeprefix("kitti_"): v for k, v in cols.items()}


def _kitti_components(
    gi: NDArrayInt,
    di: NDArrayInt,
    iou: NDArrayFloat,
    sim_pair: NDArrayFloat,
    score: NDArrayFloat,
    wg: NDArrayFloat,
    wd: NDArrayFloat,
    n_gt: int,
    n_det: int,
) -> dict[str, NDArrayAny]:
    """KITTI matching of the non-trivial components (local indices, canonical order preserved)."""
    comp_g, comp_d = components(n_gt, n_det, gi, di)
    gt_rank = rank_within(comp_g, np.arange(n_gt))
    out: dict[str, NDArrayAny] = {
        "kitti_tp": np.zeros(n_det, dtype=bool),
        "kitti_gt": np.full(n_det, -1, dtype=np.int64),
        "kitti_iou": np.full(n_det, np.nan),
        "kitti_pass1_tp": np.zeros(n_det, dtype=bool),
        "kitti_pass1_gt_weight": np.full(n_det, np.nan),
    }
    # First pass: every detection admitted, each ground truth takes its highest-scoring free candidate.
    ch1 = greedy_rounds(comp_d[di], gt_rank[gi], -score[di], di)
    out["kitti_pass1_tp"][di[ch1]] = True
    out["kitti_pass1_gt_weight"][di[ch1]] = wg[gi[ch1]]

    # Score levels: within each component, the distinct detection scores in descending order. Instance
    # (component, level) admits the component's detections with score >= that level's score.
    order = np.lexsort((-score, comp_d))
    c_sorted, s_sorted = comp_d[order], score[order]
    new_comp = np.r_[True, c_sorted[1:] != c_sorted[:-1]]
    new_level = new_comp | np.r_[True, s_sorted[1:] != s_sorted[:-1]]
    inst_sorted = np.cumsum(new_level) - 1
    n_inst = int(inst_sorted[-1]) + 1
    inst_of_det = np.empty(n_det, dtype=np.int64)
    inst_of_det[order] = inst_sorted
    comp_of_inst = c_sorted[new_level]
    n_comp = int(comp_d.max()) + 1
    first_inst_of_comp = np.full(n_comp, -1, dtype=np.int64)
    first_inst_of_comp[c_sorted[new_comp]] = inst_sorted[new_comp]
    last_inst_of_comp = np.full(n_comp, -1, dtype=np.int64)
    last_inst_of_comp[c_sorted[new_comp]] = np.r_[inst_sorted[np.flatnonzero(new_comp)[1:] - 1], inst_sorted[-1]]

    # A candidate pair takes part in its detection's level and every lower one.
    p_first = inst_of_det[di]
    p_last = last_inst_of_comp[comp_d[di]]
    counts = p_last - p_first + 1
    row_pair = np.repeat(np.arange(len(gi)), counts)
    row_inst = np.repeat(p_first, counts) + (
        np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    )
    ch = greedy_rounds(row_inst, gt_rank[gi[row_pair]], -iou[row_pair], di[row_pair])
    ci, cp = row_inst[ch], row_pair[ch]
    tp = np.bincount(ci, minlength=n_inst).astype(np.float64)
    sim = np.bincount(ci, weights=sim_pair[cp], minlength=n_inst)
    tp_w = np.bincount(ci, weights=wg[gi[cp]], minlength=n_inst)
    assigned_w = np.bincount(ci, weights=wd[di[cp]], minlength=n_inst)
    # Admitted detections per instance: cumulative over the component's levels.
    n_at = np.bincount(inst_of_det, minlength=n_inst).astype(np.float64)
    w_at = np.bincount(inst_of_det, weights=wd, minlength=n_inst)
    base = first_inst_of_comp[comp_of_inst]
    cum_n, cum_w = np.cumsum(n_at), np.cumsum(w_at)
    valid_n = cum_n - np.where(base > 0, cum_n[np.maximum(base - 1, 0)], 0.0)
    valid_w = cum_w - np.where(base > 0, cum_w[np.maximum(base - 1, 0)], 0.0)
    stats = np.stack([tp, valid_n - tp, sim, tp_w, valid_w - assigned_w], axis=1)
    prev = np.vstack([np.zeros((1, 5)), stats[:-1]])
    prev[np.r_[True, comp_of_inst[1:] != comp_of_inst[:-1]]] = 0.0
    delta = stats - prev
    rep = order[new_level]  # the first detection (canonical order) of each level carries its delta
    for k, name in enumerate(("kitti_d_tp", "kitti_d_fp", "kitti_d_sim", "kitti_d_tp_w", "kitti_d_fp_w")):
        col = np.zeros(n_det)
        col[rep] = delta[:, k]
        out[name] = col

    # The lowest level of each component admits every detection: the inspectable match.
    lowest = ch & (row_inst == last_inst_of_comp[comp_d[di[row_pair]]])
    mp = row_pair[lowest]
    out["kitti_tp"][di[mp]] = True
    out["kitti_gt"][di[mp]] = gi[mp]
    out["kitti_iou"][di[mp]] = iou[mp]
    return out
