"""KITTI AP and AOS (R40 and R11) of one group of matches.

Source: the KITTI object eval as ported in OpenPCDet ``pcdet/datasets/kitti/kitti_object_eval_python/eval.py``
(``get_thresholds``, ``eval_class``, ``get_mAP``, ``get_mAP_R40``), metric 2 (3D):

* thresholds: the scores of the first-pass true positives, sorted descending, thinned by ``get_thresholds`` to at
  most 41 values approximating recall 0, 1/40, ..., 1;
* at each threshold t (detections with score >= t): ``recall = tp / n_gt``, ``precision = tp / (tp + fp)``,
  ``aos = sum((1 + cos dyaw) / 2 over tp) / (tp + fp)``; slots past the last threshold stay 0;
* envelope ``p[i] = max(p[i:])`` (also for aos);
* ``AP_R40 = sum(p[1:41]) / 40`` (recall 0 excluded, Simonelli et al. 2019), in [0, 1] (KITTI prints x 100);
* ``AP_R11 = sum(p[0:41:4]) / 11`` (``get_mAP``: the slots of recall 0, 0.1, ..., 1 on the same 41-point
  curve, the original devkit's 11-point AP); AOS likewise. With another ``num_sample_pts`` the recall levels
  k/10 fall on slots ``k (n - 1) / 10``, which exist only when ``n - 1`` is a multiple of 10; otherwise R11
  is NaN (KITTI's ``get_mAP`` hard-codes the stride 4 of its 41 points).

No ground truth: no threshold, AP = AOS = 0 for both samplings (what ``eval_class`` yields).

Deliberate differences: AOS uses the yaw difference of the 3D matches (KITTI's uses the observation angle
alpha on 2D image boxes, meaningless without a camera); no difficulty levels (no ignored boxes).

Inverse-distance variant (ID-AP, ours): the same matches; a true positive counts its ground truth's weight,
a false positive its own, ``n_gt`` becomes the summed ground-truth weight, and the thresholds are chosen by
``get_thresholds`` on the weighted recall. With equal weights it is exactly AP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.pipeline.metrics.nuscenes import devkit_order

__all__ = ["KittiResult", "get_thresholds", "kitti_ap", "r11_slots"]


def r11_slots(num_sample_pts: int) -> slice | None:
    """The slots of recall 0, 0.1, ..., 1 on a ``num_sample_pts`` curve (``0:41:4`` for KITTI's 41), or None
    when the curve has no slot at every tenth."""
    steps = num_sample_pts - 1
    return slice(0, num_sample_pts, steps // 10) if steps % 10 == 0 else None


@dataclass(frozen=True, kw_only=True)
class KittiResult:
    """AP and AOS of one group, R40 and R11 from the same curve.

    Attributes:
        ap: AP_R40 in [0, 1].
        aos: AOS_R40 in [0, 1] (0 for the weighted variant, which has no AOS).
        ap_r11: AP_R11 in [0, 1] (NaN when ``n_pts - 1`` is not a multiple of 10).
        aos_r11: AOS_R11 in [0, 1] (same).
        precision: ``(n_pts,)`` enveloped precision at the thresholds.
        thresholds: ``(T,)`` score thresholds, ``T <= n_pts``.
        has_gt: Whether the group had any ground truth.
    """

    ap: float
    aos: float
    ap_r11: float
    aos_r11: float
    precision: NDArrayFloat
    thresholds: NDArrayFloat
    has_gt: bool


def get_thresholds(scores: NDArrayFloat, recall: NDArrayFloat, num_sample_pts: int = 41) -> NDArrayFloat:
    """KITTI's ``get_thresholds``: score thresholds approximating evenly spaced recall levels.

    Args:
        scores: ``(N,)`` true-positive scores sorted descending.
        recall: ``(N,)`` recall after each of them (KITTI: ``(i + 1) / num_gt``).
        num_sample_pts: Number of recall levels (41).

    Returns:
        ``(T,)`` thresholds, ``T <= num_sample_pts``.
    """
    n = len(scores)
    if n == 0:
        return np.zeros(0)
    right = np.r_[recall[1:], recall[-1]]
    step = 1 / (num_sample_pts - 1.0)
    thresholds: list[float] = []
    current = 0.0
    i = 0
    # A loop over recall levels (at most num_sample_pts), not over boxes: each step finds, vectorised, the
    # first score KITTI's per-score loop would keep.
    while i < n and len(thresholds) < num_sample_pts:
        keep = ~((right[i:] - current) < (current - recall[i:]))
        keep[-1] = True
        i += int(np.argmax(keep))
        thresholds.append(float(scores[i]))
        current += step
        i += 1
    return np.asarray(thresholds, dtype=np.float64)


def kitti_ap(
    score: NDArrayFloat,
    d_tp: NDArrayFloat,
    d_fp: NDArrayFloat,
    d_sim: NDArrayFloat,
    pass1_tp: NDArrayBool,
    num_gt: float,
    *,
    gt_weight: NDArrayFloat | None = None,
    pass1_weight: NDArrayFloat | None = None,
    num_sample_pts: int = 41,
    order: NDArrayInt | None = None,
    by_score: NDArrayInt | None = None,
) -> KittiResult:
    """AP and AOS (R40 and R11) of one class (and slice) from its KITTI matches.

    Args:
        score: ``(N,)`` detection scores.
        d_tp: ``(N,)`` change of the true-positive count (or weight) once the threshold reaches the score.
        d_fp: ``(N,)`` same for false positives.
        d_sim: ``(N,)`` same for the orientation similarity (pass zeros when no AOS is wanted).
        pass1_tp: ``(N,)`` first-pass true positives (their scores define the thresholds).
        num_gt: Number of ground truths (ignored when ``gt_weight`` is given).
        gt_weight: ``(M,)`` ground-truth weights (weighted variant); ``None`` = KITTI's unweighted recall
            ``(i + 1) / num_gt`` for the thresholds.
        pass1_weight: ``(N,)`` weight of each first-pass true positive's ground truth; needed with
            ``gt_weight``.
        num_sample_pts: 41 for R40 (and KITTI's R11).
        order: ``devkit_order(score)`` and
        by_score: ``np.argsort(score)``, when the caller has them already (the AP, AOS, BEV and ID variants of
            one group share them: one sort each instead of two per call).

    Returns:
        AP and AOS with the precision curve and thresholds.
    """
    zeros = np.zeros(num_sample_pts)
    r11 = r11_slots(num_sample_pts)
    empty_r11 = 0.0 if r11 is not None else float("nan")
    scale = 1.0
    if gt_weight is not None:
        if pass1_weight is None:
            raise ValueError("gt_weight needs pass1_weight")
        # Normalised so that equal weights are exactly 1.0 and the thresholds equal KITTI's.
        scale = float(np.max(gt_weight, initial=0.0))
        num_gt = float(np.sum(gt_weight / scale)) if scale > 0 else 0.0
    if num_gt == 0:
        return KittiResult(ap=0.0, aos=0.0, ap_r11=empty_r11, aos_r11=empty_r11, precision=zeros,
                           thresholds=np.zeros(0), has_gt=False)
    # Tie order only matters for the weighted recall; the devkit-style order keeps it deterministic. It is a
    # strict order on (score, index), so the first-pass true positives in the order of all detections are
    # exactly the devkit order of their own scores.
    if order is None:
        tp_idx = np.flatnonzero(pass1_tp)
        tp_order = tp_idx[devkit_order(score[tp_idx])]
    else:
        tp_order = order.take(np.flatnonzero(pass1_tp.take(order)))
    w = np.ones(len(tp_order)) if gt_weight is None or pass1_weight is None else pass1_weight.take(tp_order) / scale
    recall = np.cumsum(w) / num_gt
    thresholds = get_thresholds(score.take(tp_order), recall, num_sample_pts)
    if len(thresholds) == 0:
        return KittiResult(ap=0.0, aos=0.0, ap_r11=empty_r11, aos_r11=empty_r11, precision=zeros,
                           thresholds=thresholds, has_gt=True)
    if by_score is None:
        by_score = np.argsort(score)  # sums over score >= t: the order among equal scores is irrelevant
    s_sorted = score.take(by_score)
    start = np.searchsorted(s_sorted, thresholds, side="left")
    # Totals over the detections with score >= t: running sums of the deltas from the highest score down, one
    # contiguous cumsum per count (the additions, in their order, of a suffix sum over the ascending order);
    # run[k] is the sum over the top k detections, k = n - start.
    down = by_score[::-1]
    top_k = len(score) - start

    def total(delta: NDArrayFloat) -> NDArrayFloat:
        run: NDArrayFloat = np.concatenate([np.zeros(1), np.cumsum(delta.take(down))])
        at: NDArrayFloat = run[top_k]
        return at

    tp, fp, sim = total(d_tp), total(d_fp), total(d_sim)
    # Sums of weight deltas can leave -1e-17 where the exact value is 0.
    fp = np.maximum(fp, 0.0)
    precision = zeros.copy()
    aos = zeros.copy()
    precision[: len(thresholds)] = tp / (tp + fp)
    aos[: len(thresholds)] = sim / (tp + fp)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    aos = np.maximum.accumulate(aos[::-1])[::-1]
    ap = float(precision[1:].sum() / (num_sample_pts - 1))
    ap_r11 = aos_r11 = float("nan")
    if r11 is not None:
        ap_r11, aos_r11 = float(precision[r11].sum() / 11), float(aos[r11].sum() / 11)
    return KittiResult(ap=ap, aos=float(aos[1:].sum() / (num_sample_pts - 1)), ap_r11=ap_r11, aos_r11=aos_r11,
                       precision=precision, thresholds=thresholds, has_gt=True)
