"""Detection post-processing: score threshold, then class-wise greedy NMS on rotated BEV IoU.

The study (Schreier et al., Sec. 4) keeps detections with a score of at least 0.3 and applies non-maximum
suppression with an IoU threshold of 0.2. NMS here is the usual greedy rule (keep the highest-scoring box,
drop every box of the same class that overlaps it by more than the threshold, repeat), computed exactly but
without a Python loop over boxes: it proceeds in *rounds* over a dominance matrix. In each round every
undecided box dominated by a kept box is suppressed, and every undecided box with no undecided dominator is
kept; the highest-ranked undecided box is always decided, so the loop ends after at most as many rounds as
the longest chain of overlaps (one to three in practice).

Boxes may carry a ``group`` label (for example the episode of a batch of scenes): boxes of different groups
never suppress each other, so many scenes are post-processed in one call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.geometry import bev_iou_pairs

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
    return boxes[:, [0, 1, 3, 4, 6]]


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
    # Candidate pairs: same class and group, higher rank first, circumscribed circles that meet. Only those
    # go to the (costly) rotated IoU, so a crowded batch stays cheap.
    radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    dist = np.hypot(boxes[:, None, 0] - boxes[None, :, 0], boxes[:, None, 1] - boxes[None, :, 1])
    cand = ((classes[:, None] == classes[None, :]) & (g[:, None] == g[None, :])
            & (rank[:, None] < rank[None, :]) & (dist <= radius[:, None] + radius[None, :]))
    ii, jj = np.nonzero(cand)
    dominates = np.zeros((n, n), dtype=bool)
    if ii.size:
        bev = _bev(boxes)
        touch = bev_overlap(bev[ii], bev[jj])
        ii, jj = ii[touch], jj[touch]
    if ii.size:
        iou = bev_iou_pairs(bev[ii], bev[jj])
        over = iou > iou_threshold
        dominates[ii[over], jj[over]] = True
    kept = np.zeros(n, dtype=bool)
    undecided = np.ones(n, dtype=bool)
    while undecided.any():
        suppressed = undecided & (dominates & kept[:, None]).any(axis=0)
        undecided &= ~suppressed
        free = undecided & ~(dominates & undecided[:, None]).any(axis=0)
        kept |= free
        undecided &= ~free
    return kept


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
