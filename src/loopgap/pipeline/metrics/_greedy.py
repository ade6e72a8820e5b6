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
