"""Vectorised building blocks of the matchers: candidate pairs, their components, greedy rounds.

Both protocols match greedily inside one frame and one class. Only *candidate* pairs can ever match
(IoU above the threshold, or centre distance below it), and boxes that share no chain of candidate pairs
never influence each other. So the episode's candidate graph is split into connected components and every
component is resolved independently, all at once, in *rounds*: in round r the r-th "driver" of every
component (the r-th ground truth for KITTI, the r-th detection by score for nuScenes) takes its preferred
free "target". The number of rounds is the size of the largest component, usually 1 or 2; there is no
Python loop over boxes.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt


def group_keys(*columns: NDArrayInt) -> NDArrayInt:
    """Dense integer key of each row of several integer columns (equal rows -> equal keys)."""
    if len(columns[0]) == 0:
        return np.zeros(0, dtype=np.int64)
    key = np.zeros(len(columns[0]), dtype=np.int64)
    for col in columns:
        _, inv = np.unique(np.asarray(col, dtype=np.int64), return_inverse=True)
        inv = inv.reshape(-1).astype(np.int64)
        key = key * (int(inv.max()) + 1) + inv
        _, key = np.unique(key, return_inverse=True)
        key = key.reshape(-1).astype(np.int64)
    return key


def frame_class_keys(
    frame_gt: NDArrayInt, class_gt: NDArrayInt, frame_det: NDArrayInt, class_det: NDArrayInt, n_classes: int
) -> tuple[NDArrayInt, NDArrayInt]:
    """Integer key of (frame, class) for ground truths and detections (equal pairs -> equal keys, >= 0)."""
    if len(frame_gt) + len(frame_det) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    lo = min(int(frame_gt.min(initial=2**62)), int(frame_det.min(initial=2**62)))
    hi = max(int(frame_gt.max(initial=-(2**62))), int(frame_det.max(initial=-(2**62))))
    if (hi - lo + 1) * n_classes < 2**40:
        return (frame_gt - lo) * n_classes + class_gt, (frame_det - lo) * n_classes + class_det
    keys = group_keys(np.r_[frame_gt, frame_det], np.r_[class_gt, class_det])
    return keys[: len(frame_gt)], keys[len(frame_gt) :]


def same_key_pairs(key_gt: NDArrayInt, key_det: NDArrayInt) -> tuple[NDArrayInt, NDArrayInt]:
    """Every (ground truth, detection) pair with equal keys.

    Args:
        key_gt: ``(G,)`` keys of the ground truths.
        key_det: ``(D,)`` keys of the detections.

    Returns:
        ``(P,)`` ground-truth and ``(P,)`` detection indices, sorted by detection, then ground truth.
    """
    order = np.argsort(key_gt, kind="stable")
    sorted_keys = key_gt[order]
    start = np.searchsorted(sorted_keys, key_det, side="left")
    end = np.searchsorted(sorted_keys, key_det, side="right")
    counts = end - start
    det = np.repeat(np.arange(len(key_det), dtype=np.int64), counts)
    offset = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    gt = order[np.repeat(start, counts) + offset]
    return gt.astype(np.int64), det


def components(n_gt: int, n_det: int, gt: NDArrayInt, det: NDArrayInt) -> tuple[NDArrayInt, NDArrayInt]:
    """Connected components of the bipartite candidate graph.

    Args:
        n_gt: Number of ground truths.
        n_det: Number of detections.
        gt: ``(P,)`` ground-truth end of each candidate pair.
        det: ``(P,)`` detection end of each candidate pair.

    Returns:
        ``(G,)`` and ``(D,)`` component labels (isolated boxes get their own component).
    """
    n = n_gt + n_det
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    graph = coo_matrix((np.ones(len(gt), dtype=np.int8), (gt, n_gt + det)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    labels = labels.astype(np.int64)
    return labels[:n_gt], labels[n_gt:]


def rank_within(group: NDArrayInt, *sort_keys: NDArrayFloat | NDArrayInt) -> NDArrayInt:
    """Rank of each element inside its group, ordered by ``sort_keys`` (last key is the primary one).

    Args:
        group: ``(N,)`` group labels.
        *sort_keys: ``(N,)`` arrays in ``np.lexsort`` order (the last one sorts first).

    Returns:
        ``(N,)`` 0-based rank of each element among the elements of its group.
    """
    n = len(group)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((*sort_keys, group))
    g = group[order]
    first = np.r_[True, g[1:] != g[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(n), 0))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n) - start
    return rank


def greedy_rounds(
    instance: NDArrayInt, driver_rank: NDArrayInt, preference: NDArrayFloat, target: NDArrayInt
) -> NDArrayBool:
    """Sequential greedy assignment, run for many independent instances at once.

    In each instance the drivers act in rank order; each takes the candidate target it prefers most (lowest
    ``preference``, ties to the lowest target index) among those not yet taken in that instance, or nothing.

    Args:
        instance: ``(R,)`` instance of each candidate row.
        driver_rank: ``(R,)`` rank of the row's driver inside its instance (unique per driver).
        preference: ``(R,)`` lower is preferred.
        target: ``(R,)`` target index of the row.

    Returns:
        ``(R,)`` whether the row's pair was assigned.
    """
    n = len(instance)
    chosen = np.zeros(n, dtype=bool)
    if n == 0:
        return chosen
    order = np.lexsort((target, preference, instance, driver_rank))
    _, slot = np.unique(instance * (int(target.max()) + 1) + target, return_inverse=True)
    slot = slot.reshape(-1)
    taken = np.zeros(int(slot.max()) + 1, dtype=bool)
    ranks = driver_rank[order]
    bounds = np.flatnonzero(np.r_[True, ranks[1:] != ranks[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        rows = order[a:b]
        rows = rows[~taken[slot[rows]]]
        if len(rows) == 0:
            continue
        inst = instance[rows]
        first = rows[np.r_[True, inst[1:] != inst[:-1]]]
        chosen[first] = True
        taken[slot[first]] = True
    return chosen


def near_pairs(
    key_gt: NDArrayInt, x_gt: NDArrayFloat, key_det: NDArrayInt, x_det: NDArrayFloat, radius: float
) -> tuple[NDArrayInt, NDArrayInt]:
    """Pairs with equal keys whose x differ by less than ``radius`` (a superset of those closer than it).

    The ground truths are sorted by (key, x-cell of size ``radius``); each detection's candidates are then the
    contiguous run of its own and the two neighbouring cells, found by binary search. The caller applies the
    exact distance or overlap test to the pairs.

    Args:
        key_gt: ``(G,)`` group keys (frame and class) of the ground truths.
        x_gt: ``(G,)`` x of the ground truths.
        key_det: ``(D,)`` group keys of the detections.
        x_det: ``(D,)`` x of the detections.
        radius: Search radius in the units of x (> 0).

    Returns:
        ``(P,)`` ground-truth and ``(P,)`` detection indices.
    """
    if len(key_gt) == 0 or len(key_det) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    lo = min(float(x_gt.min()), float(x_det.min()))
    hi = max(float(x_gt.max()), float(x_det.max()))
    span = int(np.floor((hi - lo) / radius)) + 3 if radius > 0 and np.isfinite(radius) else -1
    n_keys = int(max(key_gt.max(), key_det.max())) + 1
    if span <= 0 or span * n_keys >= 2**62:
        return same_key_pairs(key_gt, key_det)
    cell_gt = np.floor((x_gt - lo) / radius).astype(np.int64) + 1
    cell_det = np.floor((x_det - lo) / radius).astype(np.int64) + 1
    comp_gt = key_gt * span + cell_gt
    # The order of candidates inside a cell does not matter (the matchers sort their rows), so no stable sort.
    order = np.argsort(comp_gt)
    sorted_comp = comp_gt[order]
    # Sorted queries make the binary searches cache-friendly (several times faster than random ones).
    order_det = np.argsort(key_det * span + cell_det)
    query = (key_det * span + cell_det)[order_det]
    start = np.searchsorted(sorted_comp, query - 1, side="left")
    end = np.searchsorted(sorted_comp, query + 1, side="right")
    counts = end - start
    det = np.repeat(order_det.astype(np.int64), counts)
    offset = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    gt = order[np.repeat(start, counts) + offset]
    return gt.astype(np.int64), det


def trivial_pairs(gt: NDArrayInt, det: NDArrayInt, n_gt: int, n_det: int) -> NDArrayBool:
    """``(P,)`` whether each candidate pair is a whole component (its two boxes have no other candidate)."""
    deg_gt = np.bincount(gt, minlength=n_gt)
    deg_det = np.bincount(det, minlength=n_det)
    unique: NDArrayBool = (deg_gt[gt] == 1) & (deg_det[det] == 1)
    return unique
