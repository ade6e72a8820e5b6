"""Detection post-processing: score threshold, then class-wise greedy NMS on rotated BEV IoU.

The study (Schreier et al., Sec. 4) keeps detections with a score of at least 0.3 and applies non-maximum
suppression with an IoU threshold of 0.2. NMS here is the usual greedy rule (keep the highest-scoring box,
drop every box of the same class that overlaps it by more than the threshold, repeat), computed exactly but
without a Python loop over boxes: it proceeds in *rounds* over a dominance matrix. In each round every
undecided box dominated by a kept box is suppressed, and every undecided box with no undecided dominator is
kept; the highest-ranked undecided box is always decided, so the loop ends after at most as many rounds as
the longest chain of overlaps (one to three in practice). The dominance relation is kept as an edge list over
the candidate pairs only (same group and class, circumscribed circles meeting, rectangles overlapping).

Boxes may carry a ``group`` label (for example the episode of a batch of scenes): boxes of different groups
never suppress each other, so many scenes are post-processed in one call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.geometry import BEV_OF_BOX, bev_iou_pairs

__all__ = ["PostprocessConfig", "bev_overlap", "nms_bev", "postprocess"]


@dataclass(frozen=True)
class PostprocessConfig:
    """Settings of :func:`postprocess` (the study's values).

    Attributes:
        score_threshold: Detections with a lower score are dropped (kept if equal).
        nms_iou: A box overlapping a kept higher-scoring box of its class by more than this is dropped.
    """

    score_threshold: float = 0.3
    nms_iou: float = 0.2


def _bev(boxes: NDArrayFloat) -> NDArrayFloat:
    """(N, 7) x, y, z, l, w, h, yaw -> (N, 5) x, y, l, w, yaw."""
    return boxes[:, BEV_OF_BOX]


def bev_overlap(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayBool:
    """Whether aligned pairs of BEV rectangles overlap (separating-axis test; touching counts as overlap).

    A cheap exact *boolean* test used to skip the rotated-IoU kernel for pairs that cannot overlap; areas and
    IoUs always come from :mod:`loopgap.geometry`.

    Args:
        a: ``(P, 5)`` boxes ``x, y, l, w, yaw``.
        b: ``(P, 5)`` boxes.

    Returns:
        ``(P,)`` True where the rectangles intersect.
    """
    d = b[:, :2] - a[:, :2]
    out = np.ones(a.shape[0], dtype=bool)
    ca, sa, cb, sb = np.cos(a[:, 4]), np.sin(a[:, 4]), np.cos(b[:, 4]), np.sin(b[:, 4])
    # The four candidate separating axes: both boxes' length and width directions.
    for ux, uy in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        ra = 0.5 * (a[:, 2] * np.abs(ca * ux + sa * uy) + a[:, 3] * np.abs(-sa * ux + ca * uy))
        rb = 0.5 * (b[:, 2] * np.abs(cb * ux + sb * uy) + b[:, 3] * np.abs(-sb * ux + cb * uy))
        out &= np.abs(d[:, 0] * ux + d[:, 1] * uy) <= ra + rb
    return out


def nms_bev(
    boxes: NDArrayFloat,
    scores: NDArrayFloat,
    classes: NDArrayInt,
    iou_threshold: float,
    groups: NDArrayInt | None = None,
) -> NDArrayBool:
    """Greedy class-wise NMS on rotated BEV IoU.

    Args:
        boxes: ``(N, 7)`` boxes x, y, z, l, w, h, yaw.
        scores: ``(N,)`` confidences; ties are broken by input order (stable sort).
        classes: ``(N,)`` integer class codes; only boxes of the same class suppress each other.
        iou_threshold: Suppress when the BEV IoU is strictly greater than this.
        groups: ``(N,)`` optional group labels (e.g. scene index); only boxes of the same group interact.

    Returns:
        ``(N,)`` keep mask.

    Raises:
        ValueError: Malformed inputs.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    scores = np.asarray(scores, dtype=np.float64)
    classes = np.asarray(classes)
    n = boxes.shape[0] if boxes.ndim == 2 else -1
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"boxes: expected shape (N, 7), got {boxes.shape}")
    if scores.shape != (n,) or classes.shape != (n,):
        raise ValueError(f"scores and classes must have shape ({n},), got {scores.shape} and {classes.shape}")
    g = np.zeros(n, dtype=np.int64) if groups is None else np.asarray(groups)
    if g.shape != (n,):
        raise ValueError(f"groups must have shape ({n},), got {g.shape}")
    if n == 0:
        return np.zeros(0, dtype=bool)
    order = np.argsort(-scores, kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    src, dst = _candidate_pairs(boxes, classes, g)
    # Each candidate pair as an edge from the higher-ranked box to the lower-ranked one.
    swap = rank[src] > rank[dst]
    src, dst = np.where(swap, dst, src), np.where(swap, src, dst)
    if src.size:
        bev = _bev(boxes)
        touch = bev_overlap(bev[src], bev[dst])
        src, dst = src[touch], dst[touch]
    if src.size:
        over = bev_iou_pairs(bev[src], bev[dst]) > iou_threshold
        src, dst = src[over], dst[over]
    kept = np.zeros(n, dtype=bool)
    undecided = np.ones(n, dtype=bool)
    while undecided.any():
        # Suppressed: dominated by a kept box. Kept: no undecided box dominates it any more.
        suppressed = np.zeros(n, dtype=bool)
        suppressed[dst[kept[src]]] = True
        undecided &= ~suppressed
        blocked = np.zeros(n, dtype=bool)
        blocked[dst[undecided[src]]] = True
        free = undecided & ~blocked
        kept |= free
        undecided &= ~free
    return kept


def _candidate_pairs(boxes: NDArrayFloat, classes: NDArrayInt, groups: NDArrayInt) -> tuple[NDArrayInt, NDArrayInt]:
    """Unordered pairs ``(i, j)`` of the same group and class whose circumscribed circles meet.

    Pairs are enumerated within each (group, class) block only, so a batch of many scenes costs the sum of
    the squared block sizes rather than the square of the total.
    """
    n = boxes.shape[0]
    key = np.lexsort((classes, groups))
    gk, ck = groups[key], classes[key]
    new_block = np.ones(n, dtype=bool)
    new_block[1:] = (gk[1:] != gk[:-1]) | (ck[1:] != ck[:-1])
    block_id = np.cumsum(new_block) - 1
    block_end = np.bincount(block_id).cumsum()[block_id]  # one past the last member of each element's block
    # For sorted position p, partners are p+1 .. block_end-1.
    counts = block_end - np.arange(n) - 1
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pi = np.repeat(np.arange(n), counts)
    offsets = np.cumsum(counts) - counts
    pj = pi + 1 + (np.arange(total) - np.repeat(offsets, counts))
    a, b = key[pi], key[pj]
    radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    near = np.hypot(boxes[a, 0] - boxes[b, 0], boxes[a, 1] - boxes[b, 1]) <= radius[a] + radius[b]
    return a[near], b[near]


def postprocess(
    boxes: NDArrayFloat,
    scores: NDArrayFloat,
    classes: NDArrayInt,
    cfg: PostprocessConfig = PostprocessConfig(),  # noqa: B008 - frozen, hence safe as a default
    groups: NDArrayInt | None = None,
) -> NDArrayInt:
    """Score threshold, then class-wise NMS.

    Args:
        boxes: ``(N, 7)`` raw detector boxes.
        scores: ``(N,)`` confidences.
        classes: ``(N,)`` integer class codes.
        cfg: Thresholds.
        groups: ``(N,)`` optional group labels (see :func:`nms_bev`).

    Returns:
        ``(K,)`` indices of the surviving detections, in input order.
    """
    scores = np.asarray(scores, dtype=np.float64)
    idx = np.flatnonzero(scores >= cfg.score_threshold)
    keep = nms_bev(np.asarray(boxes, dtype=np.float64)[idx], scores[idx], np.asarray(classes)[idx],
                   cfg.nms_iou, None if groups is None else np.asarray(groups)[idx])
    return idx[keep]
