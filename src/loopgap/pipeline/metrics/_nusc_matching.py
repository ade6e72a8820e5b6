"""nuScenes matching of one evaluation slice: candidates, the devkit's greedy assignment, TP error terms.

nuscenes-devkit ``eval/detection/algo.py: accumulate``: detections in descending score (ties: the later
detection first, as ``sorted((v, i))[::-1]``), each takes the closest not-yet-taken ground truth of its frame
and class (ties: the first ground truth); a match needs BEV centre distance ``< nusc_dist_th_m`` (strict).
TP errors as ``eval/common/utils.py``. :func:`loopgap.pipeline.metrics.matching.match_episode` is the entry.
"""

from __future__ import annotations

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics._greedy import components, greedy_rounds, near_pairs, rank_within, trivial_pairs
from loopgap.pipeline.metrics.boxes import BoxSet
from loopgap.pipeline.metrics.nuscenes import devkit_order


def _nusc_candidates(
    gt: BoxSet, det: BoxSet, keys_gt: NDArrayInt, keys_det: NDArrayInt, cfg: MetricsConfig
) -> tuple[NDArrayInt, NDArrayInt, NDArrayFloat]:
    """Same frame and class, BEV centre distance ``< nusc_dist_th_m``: ``(P,)`` gt, det, distance."""
    th = cfg.nusc_dist_th_m
    # Contiguous copies: gathers from them are much faster than from the strided box columns.
    xg, yg = np.ascontiguousarray(gt.boxes[:, 0]), np.ascontiguousarray(gt.boxes[:, 1])
    xd, yd = np.ascontiguousarray(det.boxes[:, 0]), np.ascontiguousarray(det.boxes[:, 1])
    gi, di = near_pairs(keys_gt, xg, keys_det, xd, th)
    dx = xg.take(gi) - xd.take(di)
    dy = yg.take(gi) - yd.take(di)
    # sqrt of the sum of squares, as np.linalg.norm in the devkit's center_distance.
    dist = np.sqrt(dx * dx + dy * dy)
    cand = np.flatnonzero(dist < th)
    return gi.take(cand), di.take(cand), dist.take(cand)


def _nusc_candidates_dense(
    gt: BoxSet, det: BoxSet, keys_gt: NDArrayInt, keys_det: NDArrayInt, th: float
) -> tuple[NDArrayInt, NDArrayInt, NDArrayFloat]:
    """:func:`_nusc_candidates` (the same pairs, in another order) for ``loopgap eval``'s one search at its
    largest threshold: the ground truths sorted by (key, x-cell of ``th / 2``) and each detection's run of the
    five cells around its own read from the cells' start offsets (a count per cell instead of two binary
    searches per detection; a 10 m strip at 4 m instead of 12 m). Falls back to :func:`_nusc_candidates`
    where the cells would outnumber the boxes many times."""
    xg, yg = np.ascontiguousarray(gt.boxes[:, 0]), np.ascontiguousarray(gt.boxes[:, 1])
    xd, yd = np.ascontiguousarray(det.boxes[:, 0]), np.ascontiguousarray(det.boxes[:, 1])
    if len(xg) == 0 or len(xd) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)
    cell = th / 2
    lo = min(float(xg.min()), float(xd.min()))
    # Columns from 2, with two empty ones on each side, so that a run never reaches into the next key.
    span = int(np.floor((max(float(xg.max()), float(xd.max())) - lo) / cell)) + 5 if np.isfinite(th) and th > 0 else 0
    n_cells = (int(max(keys_gt.max(), keys_det.max())) + 1) * span
    if span == 0 or n_cells > 8 * (len(xg) + len(xd)):
        return _nusc_candidates(gt, det, keys_gt, keys_det, MetricsConfig(nusc_dist_th_m=th))
    comp_g = keys_gt * span + np.floor((xg - lo) / cell).astype(np.int64) + 2
    comp_d = keys_det * span + np.floor((xd - lo) / cell).astype(np.int64) + 2
    order = np.argsort(comp_g)
    first = np.zeros(n_cells + 1, dtype=np.int64)
    np.cumsum(np.bincount(comp_g, minlength=n_cells), out=first[1:])
    start = first.take(comp_d - 2)
    counts = first.take(comp_d + 3) - start
    # Position in the sorted ground truths of each (detection, ground truth) pair: runs from each start.
    j = np.repeat(start - (np.cumsum(counts) - counts), counts) + np.arange(int(counts.sum()), dtype=np.int64)
    # Gathers from the sorted coordinates are nearly sequential; the ground-truth index only for the kept pairs.
    dx = xg.take(order).take(j) - np.repeat(xd, counts)
    dy = yg.take(order).take(j) - np.repeat(yd, counts)
    # sqrt of the sum of squares, as np.linalg.norm in the devkit's center_distance.
    dist = np.sqrt(dx * dx + dy * dy)
    cand = np.flatnonzero(dist < th)
    di = np.repeat(np.arange(len(xd), dtype=np.int64), counts)
    return order.take(j.take(cand)), di.take(cand), dist.take(cand)


def _nusc_resolve(n_gt: int, score: NDArrayFloat, cgi: NDArrayInt, cdi: NDArrayInt, cdist: NDArrayFloat) -> NDArrayInt:
    """nuScenes greedy matching given the candidates; returns ``(D,)`` matched ground-truth index or -1."""
    n_det = len(score)
    matched = np.full(n_det, -1, dtype=np.int64)
    # A pair that is a whole component matches whatever the order.
    triv = trivial_pairs(cgi, cdi, n_gt, n_det)
    matched[cdi[triv]] = cgi[triv]
    rgi, rdi, rdist = cgi[~triv], cdi[~triv], cdist[~triv]
    if len(rgi) == 0:
        return matched
    ug, lg = np.unique(rgi, return_inverse=True)
    ud, ld = np.unique(rdi, return_inverse=True)
    lg, ld = lg.reshape(-1), ld.reshape(-1)
    _, comp_d = components(len(ug), len(ud), lg, ld)
    # Score descending, ties: larger index first (the devkit's sorted((v, i))[::-1]); ud is ascending, so
    # local order is canonical order.
    rank = rank_within(comp_d, -np.arange(len(ud)), -score[ud])
    chosen = greedy_rounds(comp_d[ld], rank[ld], rdist, lg)
    matched[ud[ld[chosen]]] = ug[lg[chosen]]
    return matched


def _nusc_resolve_subsets(n_gt: int, score: NDArrayFloat, cgi: NDArrayInt, cdi: NDArrayInt, cdist: NDArrayFloat,
                          subsets: list[NDArrayBool], like: list[int | None] | None = None,
                          order: NDArrayInt | None = None) -> NDArrayInt:
    """:func:`_nusc_resolve` of several subsets of one candidate set at once (``loopgap eval``: every distance
    bin at every threshold); returns ``(K, D)`` matched ground-truth index or -1 per subset.

    A subset's components lie inside those of the full candidate graph, and two of its components share no
    box, so the devkit's greedy order inside each full component (descending score, ties: the later
    detection first), restricted to the subset, resolves all of the subset's components there at once: the
    components, ranks and the row order by (rank, component, distance, ground truth) are found once for the
    full graph and each subset keeps its rows in that order. A pair that is a whole component (of the full
    graph, or of a subset) matches whatever the order. A subset that keeps the same pairs as an earlier one
    (``like``) in a full component has that one's matches there (a distance bin's at a threshold are mostly
    the whole range's): only the components where they differ are solved for it.

    Args:
        n_gt: Number of ground truths.
        score: ``(D,)`` detection scores.
        cgi: ``(P,)`` ground truth of each candidate pair.
        cdi: ``(P,)`` detection of each candidate pair.
        cdist: ``(P,)`` their distance (lower is preferred).
        subsets: ``K x (P,)`` which candidates each subset keeps.
        like: Per subset, an earlier subset that it mostly equals, or ``None``.
        order: ``devkit_order(score)``, when the caller has it.
    """
    n_det, n_k = len(score), len(subsets)
    matched = np.full((n_k, n_det), -1, dtype=np.int64)
    triv = trivial_pairs(cgi, cdi, n_gt, n_det)
    t_all = np.flatnonzero(triv)
    t_gi, t_di = cgi.take(t_all), cdi.take(t_all)
    for k, keep in enumerate(subsets):
        # A whole-component pair's detection has no other candidate: -1 where the subset leaves it out.
        matched[k, t_di] = np.where(keep.take(t_all), t_gi, -1)
    rest = np.flatnonzero(~triv)
    if len(rest) == 0:
        return matched
    rgi, rdi, rdist = cgi.take(rest), cdi.take(rest), cdist.take(rest)
    ug, lg = _dense(rgi, n_gt)
    ud, ld = _dense(rdi, n_det)
    _, comp_d = components(len(ug), len(ud), lg, ld)
    n_comp = int(comp_d.max()) + 1
    # Rank in the component by the devkit's order (descending score, ties: the later detection first).
    position = np.empty(n_det, dtype=np.int64)
    position[devkit_order(score) if order is None else order] = np.arange(n_det)
    by_comp = np.argsort(comp_d * n_det + position.take(ud))
    c_sorted = comp_d.take(by_comp)
    start = np.maximum.accumulate(np.where(np.r_[True, c_sorted[1:] != c_sorted[:-1]], np.arange(len(ud)), 0))
    rank = np.empty(len(ud), dtype=np.int64)
    rank[by_comp] = np.arange(len(ud)) - start
    row_rank, row_comp = rank.take(ld), comp_d.take(ld)
    # Rows by driver (rank, then component); a driver's own rows in any order: the round picks its nearest.
    row_order = np.argsort(row_rank * n_comp + row_comp)
    kept = [keep.take(rest) for keep in subsets]
    like = like or [None] * n_k
    bad: list[NDArrayBool | None] = []
    rows, copy = [], []
    for k, keep in enumerate(kept):
        j = like[k]
        if j is None:
            bad.append(None)
        else:
            # The full components in which subset k keeps other pairs than subset j.
            differ = np.zeros(n_comp, dtype=bool)
            differ[row_comp[keep != kept[j]]] = True
            bad.append(differ)
            keep = keep & differ.take(row_comp)
        r = row_order[keep.take(row_order)]
        # Pairs that are whole components of the subset match directly; the rest go through the rounds.
        g_r, d_r = lg.take(r), ld.take(r)
        alone = ((np.bincount(g_r, minlength=len(ug)).take(g_r) == 1)
                 & (np.bincount(d_r, minlength=len(ud)).take(d_r) == 1))
        matched[k, ud.take(d_r[alone])] = ug.take(g_r[alone])
        rows.append(r[~alone])
        copy.append(np.full(int((~alone).sum()), k, dtype=np.int64))
    r_all, k_all = np.concatenate(rows), np.concatenate(copy)
    ranks = row_rank.take(r_all)
    # Round-major, each subset's rows kept in their order inside a round (stable; few ranks: as int16 it is
    # a radix sort), so that the rows of one (component, subset) instance are contiguous in a round.
    by_round = np.argsort(ranks.astype(np.int16) if len(ranks) and ranks.max() < 2**15 else ranks, kind="stable")
    r_all, k_all, ranks = r_all.take(by_round), k_all.take(by_round), ranks.take(by_round)
    inst = row_comp.take(r_all) * n_k + k_all
    lg_all = lg.take(r_all)
    dist_all = rdist.take(r_all)
    slot = k_all * len(ug) + lg_all
    taken = np.zeros(n_k * len(ug), dtype=bool)
    chosen = np.zeros(len(r_all), dtype=bool)
    bounds = np.flatnonzero(np.r_[True, ranks[1:] != ranks[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        # One driver per instance in a round: it takes its nearest free ground truth (ties: the first).
        idx = np.arange(a, b)[~taken[slot[a:b]]]
        if len(idx) == 0:
            continue
        i = inst.take(idx)
        heads = np.flatnonzero(np.r_[True, i[1:] != i[:-1]])
        size = np.diff(np.r_[heads, len(idx)])
        dist = dist_all.take(idx)
        nearest = dist == np.repeat(np.minimum.reduceat(dist, heads), size)
        g = np.where(nearest, lg_all.take(idx), len(ug))
        first = idx[nearest & (g == np.repeat(np.minimum.reduceat(g, heads), size))]
        chosen[first] = True
        taken[slot[first]] = True
    c = np.flatnonzero(chosen)
    matched[k_all[c], ud.take(ld.take(r_all[c]))] = ug.take(lg_all[c])
    for k, j in enumerate(like):
        in_bad = bad[k]
        if j is not None and in_bad is not None:
            same = ud[~in_bad.take(comp_d)]
            matched[k, same] = matched[j, same]
    return matched


def _dense(index: NDArrayInt, n: int) -> tuple[NDArrayInt, NDArrayInt]:
    """``np.unique(index, return_inverse=True)`` of indices below ``n``, without a sort."""
    present = np.zeros(n, dtype=bool)
    present[index] = True
    code = np.cumsum(present) - 1
    return np.flatnonzero(present), code.take(index)


def _nusc_match(gt: BoxSet, det: BoxSet, keys_gt: NDArrayInt, keys_det: NDArrayInt, cfg: MetricsConfig) -> NDArrayInt:
    """nuScenes greedy matching of one slice; returns ``(D,)`` matched ground-truth index or -1."""
    return _nusc_resolve(len(gt), det.score, *_nusc_candidates(gt, det, keys_gt, keys_det, cfg))


def _nusc_errors(gt: BoxSet, det: BoxSet, matched: NDArrayInt) -> dict[str, NDArrayFloat]:
    """TP error terms of the matched detections (NaN elsewhere), as the devkit's eval/common/utils.py."""
    n = len(det)
    out = {k: np.full(n, np.nan) for k in _ERROR_NAMES}
    m = np.flatnonzero(matched >= 0)
    if len(m) == 0:
        return out
    for k, row in zip(_ERROR_NAMES, _nusc_pair_errors(gt, det, matched.take(m), m), strict=True):
        out[k][m] = row
    return out


_ERROR_NAMES = ("trans_err_m", "scale_err", "orient_err_rad", "vel_err_mps")


def _nusc_pair_errors(gt: BoxSet, det: BoxSet, gi: NDArrayInt, di: NDArrayInt) -> NDArrayFloat:
    """``(4, P)`` TP error terms (ATE, ASE, AOE, AVE) of the pairs ``(gi, di)``, as the devkit's
    eval/common/utils.py."""
    g = gt.boxes.take(gi, axis=0)  # np.take: fancy indexing of (N, 7) rows is ~4x slower
    d = det.boxes.take(di, axis=0)
    out = np.empty((4, len(di)))
    dx, dy = d[:, 0] - g[:, 0], d[:, 1] - g[:, 1]
    out[0] = np.sqrt(dx * dx + dy * dy)
    mn = np.minimum(g[:, 3:6], d[:, 3:6])
    inter = mn[:, 0] * mn[:, 1] * mn[:, 2]
    union = g[:, 3] * g[:, 4] * g[:, 5] + d[:, 3] * d[:, 4] * d[:, 5] - inter
    # The devkit asserts sizes > 0; a degenerate size here gives IoU 0 (error 1) instead of a crash.
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    out[1] = 1.0 - iou
    period = 2 * np.pi
    diff = (g[:, 6] - d[:, 6] + period / 2) % period - period / 2
    out[2] = np.abs(diff)
    dv = det.velocity_mps.take(di, axis=0) - gt.velocity_mps.take(gi, axis=0)
    out[3] = np.sqrt(dv[:, 0] * dv[:, 0] + dv[:, 1] * dv[:, 1])
    return out
