"""nuScenes matching of one evaluation slice: candidates, the devkit's greedy assignment, TP error terms.

nuscenes-devkit ``eval/detection/algo.py: accumulate``: detections in descending score (ties: the later
detection first, as ``sorted((v, i))[::-1]``), each takes the closest not-yet-taken ground truth of its frame
and class (ties: the first ground truth); a match needs BEV centre distance ``< nusc_dist_th_m`` (strict).
TP errors as ``eval/common/utils.py``. :func:`loopgap.pipeline.metrics.matching.match_episode` is the entry.
"""

from __future__ import annotations

import numpy as np

from loopgap._typing import NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics._greedy import components, greedy_rounds, near_pairs, rank_within, trivial_pairs
from loopgap.pipeline.metrics.boxes import BoxSet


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


def _nusc_match(gt: BoxSet, det: BoxSet, keys_gt: NDArrayInt, keys_det: NDArrayInt, cfg: MetricsConfig) -> NDArrayInt:
    """nuScenes greedy matching of one slice; returns ``(D,)`` matched ground-truth index or -1."""
    return _nusc_resolve(len(gt), det.score, *_nusc_candidates(gt, det, keys_gt, keys_det, cfg))


def _nusc_errors(gt: BoxSet, det: BoxSet, matched: NDArrayInt) -> dict[str, NDArrayFloat]:
    """TP error terms of the matched detections (NaN elsewhere), as the devkit's eval/common/utils.py."""
    n = len(det)
    out = {k: np.full(n, np.nan) for k in ("trans_err_m", "scale_err", "orient_err_rad", "vel_err_mps")}
    m = np.flatnonzero(matched >= 0)
    if len(m) == 0:
        return out
    mg = matched.take(m)
    g = gt.boxes.take(mg, axis=0)  # np.take: fancy indexing of (N, 7) rows is ~4x slower
    d = det.boxes.take(m, axis=0)
    dx, dy = d[:, 0] - g[:, 0], d[:, 1] - g[:, 1]
    out["trans_err_m"][m] = np.sqrt(dx * dx + dy * dy)
    mn = np.minimum(g[:, 3:6], d[:, 3:6])
    inter = mn[:, 0] * mn[:, 1] * mn[:, 2]
    union = g[:, 3] * g[:, 4] * g[:, 5] + d[:, 3] * d[:, 4] * d[:, 5] - inter
    # The devkit asserts sizes > 0; a degenerate size here gives IoU 0 (error 1) instead of a crash.
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    out["scale_err"][m] = 1.0 - iou
    period = 2 * np.pi
    diff = (g[:, 6] - d[:, 6] + period / 2) % period - period / 2
    out["orient_err_rad"][m] = np.abs(diff)
    dv = det.velocity_mps.take(m, axis=0) - gt.velocity_mps.take(mg, axis=0)
    out["vel_err_mps"][m] = np.sqrt(dv[:, 0] * dv[:, 0] + dv[:, 1] * dv[:, 1])
    return out
