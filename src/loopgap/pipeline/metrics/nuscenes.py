"""nuScenes AP and TP errors of one group of matches (the devkit's ``accumulate`` tail, ``calc_ap``, ``calc_tp``).

Source: nuscenes-devkit ``python-sdk/nuscenes/eval/detection/algo.py`` and ``eval/common/utils.py: cummean``.
With ``tp`` and ``fp`` the cumulative counts in descending score order (ties: later detection first):

* ``precision = tp / (tp + fp)``, ``recall = tp / npos``, both resampled on 101 recall points with
  ``np.interp(..., right=0)`` -- no precision envelope;
* ``AP = mean(max(0, p - min_precision)) / (1 - min_precision)`` over the bins strictly above ``min_recall``
  (indices 11..100);
* each TP error: the NaN-aware cumulative mean over the true positives in score order, resampled on the 101
  bins by interpolating on confidence, averaged over bins 11..max-recall bin; 1.0 when the max recall bin is
  below 11; an all-NaN error (e.g. no detector velocities) is 1 everywhere (devkit ``cummean``);
* no ground truth of the class, or no true positive: AP 0 and every error 1 (``no_predictions``).

Inverse-distance variant (ours, documented in docs/metrics.md): the cumulative counts become cumulative
weights -- a true positive adds its ground truth's weight to ``tp``, a false positive its own weight to
``fp``, ``npos`` is the summed ground-truth weight -- and the cumulative mean of each error becomes the
weighted cumulative mean ``sum(w * err) / sum(w)``. With equal weights it reduces to the devkit exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt

__all__ = ["NuscResult", "ap_of_curve", "cummean", "devkit_order", "nusc_ap_and_errors", "tp_errors_of_curve"]

#: Recall sampling of the devkit (``DetectionMetricData.nelem``).
_NELEM = 101
#: The recall points of the resampled curves (the devkit's ``np.linspace(0, 1, nelem)``).
_REC_INTERP = np.linspace(0, 1, _NELEM)
#: Names of the TP errors in the order of the ``errors`` argument.
TP_ERRORS = ("ATE", "ASE", "AOE", "AVE")


@dataclass(frozen=True)
class NuscResult:
    """AP and TP errors of one group.

    Attributes:
        ap: nuScenes AP in [0, 1].
        errors: TP error by name (``ATE`` m, ``ASE`` 1, ``AOE`` rad, ``AVE`` m/s).
        has_gt: Whether the group had any ground truth.
    """

    ap: float
    errors: dict[str, float]
    has_gt: bool


def cummean(x: NDArrayFloat, weights: NDArrayFloat | None = None) -> NDArrayFloat:
    """NaN-aware cumulative (weighted) mean; all-NaN input gives ones (devkit ``cummean``).

    Args:
        x: ``(N,)`` values, NaN = skip.
        weights: ``(N,)`` weights, or ``None`` for the devkit's unweighted mean.

    Returns:
        ``(N,)`` cumulative mean (0 before the first non-NaN value, as the devkit).
    """
    nan = np.isnan(x)
    if nan.sum() == len(x):
        return np.ones(len(x))
    if weights is None:
        sum_vals = np.nancumsum(x.astype(float))
        count_vals = np.cumsum(~nan)
    else:
        sum_vals = np.cumsum(np.where(nan, 0.0, weights * np.where(nan, 0.0, x)))
        count_vals = np.cumsum(np.where(nan, 0.0, weights))
    return np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals, dtype=float), where=count_vals != 0)


def _cummean_rows(x: NDArrayFloat, weights: NDArrayFloat | None = None) -> NDArrayFloat:
    """:func:`cummean` of every row of ``(K, N)`` ``x`` at once (the same operations along the last axis, so each
    row equals ``cummean(x[k], weights)`` bit for bit; one call instead of ``K``)."""
    nan = np.isnan(x)
    if weights is None:
        # What nancumsum computes (NaN -> 0, then cumsum), without its extra copies (it is 3x slower).
        sum_vals = np.cumsum(np.where(nan, 0.0, x), axis=1)
        count_vals = np.cumsum(~nan, axis=1)
    else:
        sum_vals = np.cumsum(np.where(nan, 0.0, weights * np.where(nan, 0.0, x)), axis=1)
        count_vals = np.cumsum(np.where(nan, 0.0, weights), axis=1)
    out = np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals, dtype=float), where=count_vals != 0)
    out[nan.all(axis=1)] = 1.0
    return out


def devkit_order(score: NDArrayFloat) -> NDArrayInt:
    """Descending score, ties: larger index first -- the devkit's ``sorted((v, i))[::-1]``.

    Args:
        score: ``(N,)`` scores.

    Returns:
        ``(N,)`` permutation.
    """
    order = np.argsort(-score)
    s = score[order]
    if len(s) > 1 and (s[1:] == s[:-1]).any():
        # Ties: a stable sort of the reversed array puts the later of equal scores first (slower, so only here).
        order = (len(score) - 1) - np.argsort(-score[::-1], kind="stable")
    return order


def _no_predictions(has_gt: bool) -> NuscResult:
    return NuscResult(ap=0.0, errors=dict.fromkeys(TP_ERRORS, 1.0), has_gt=has_gt)


def nusc_ap_and_errors(
    score: NDArrayFloat,
    is_tp: NDArrayBool,
    errors: NDArrayFloat,
    npos: float,
    *,
    gt_weight: NDArrayFloat | None = None,
    tp_weight: NDArrayFloat | None = None,
    fp_weight: NDArrayFloat | None = None,
    min_recall: float = 0.1,
    min_precision: float = 0.1,
    order: NDArrayInt | None = None,
) -> NuscResult:
    """AP and TP errors of one class (and slice), from its matches.

    Args:
        score: ``(N,)`` detection scores, in canonical order (the tie order depends on it).
        is_tp: ``(N,)`` matched flags.
        errors: ``(4, N)`` ATE, ASE, AOE, AVE of each detection (ignored where not a true positive).
        npos: Number of ground truths (ignored when ``gt_weight`` is given).
        gt_weight: ``(M,)`` weights of the ground truths (inverse-distance variant); ``None`` = devkit.
        tp_weight: ``(N,)`` weight a true positive adds (its ground truth's); needed with ``gt_weight``.
        fp_weight: ``(N,)`` weight a false positive adds (its own); needed with ``gt_weight``.
        min_recall: Recall below which nothing is averaged.
        min_precision: Precision subtracted before averaging.
        order: ``devkit_order(score)``, when the caller has it already (one sort per group serves its
            unweighted and weighted calls).

    Returns:
        The AP and the four TP errors.
    """
    n = len(score)
    weighted = gt_weight is not None
    tp_w_in, fp_w_in = np.ones(n), np.ones(n)
    if gt_weight is not None:
        if tp_weight is None or fp_weight is None:
            raise ValueError("gt_weight needs tp_weight and fp_weight")
        # Dividing by the largest weight makes equal weights exactly 1.0, so that uniform weights reproduce
        # the devkit's arithmetic bit for bit (np.interp is discontinuous at repeated recall values).
        scale = max(float(np.max(gt_weight, initial=0.0)), float(np.max(fp_weight, initial=0.0)))
        npos = float(np.sum(gt_weight / scale)) if scale > 0 else 0.0
        tp_w_in = np.where(is_tp, tp_weight, 0.0) / scale if scale > 0 else tp_w_in
        fp_w_in = fp_weight / scale if scale > 0 else fp_w_in
    if npos == 0:
        return _no_predictions(False)
    if order is None:
        order = devkit_order(score)
    # np.take for the large gathers (a boolean mask once through flatnonzero): faster than fancy indexing.
    tp_sorted = is_tp.take(order)
    if not tp_sorted.any():
        return _no_predictions(True)
    conf = score.take(order)
    if weighted:
        tp_w = tp_w_in.take(order)
        tp = np.cumsum(np.where(tp_sorted, tp_w, 0.0))
        fp = np.cumsum(np.where(tp_sorted, 0.0, fp_w_in.take(order)))
    else:
        # Counts: the cumulative sums of ones are exact, whichever way they are formed.
        tp = np.cumsum(tp_sorted, dtype=np.float64)
        fp = np.cumsum(~tp_sorted, dtype=np.float64)
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    if weighted:
        # Summed in another order, the weights of all ground truths can miss 1 by an ulp; recall 1 must stay 1.
        rec[np.abs(rec - 1.0) <= 1e-12] = 1.0
    matched = np.flatnonzero(tp_sorted)
    weights = tp_w.take(matched) if weighted else None
    # take: a column gather of a (4, N) array is ~5x faster than fancy indexing.
    means = tp_errors_of_curve(rec, conf, matched, np.take(errors, order.take(matched), axis=1), weights,
                               min_recall=min_recall)
    out = dict(zip(TP_ERRORS, means.tolist(), strict=True))
    ap = ap_of_curve(rec, prec, min_recall=min_recall, min_precision=min_precision)
    return NuscResult(ap=ap, errors=out, has_gt=True)


def ap_of_curve(rec: NDArrayFloat, prec: NDArrayFloat, *, min_recall: float, min_precision: float) -> float:
    """The devkit's ``calc_ap`` of a precision/recall curve in descending score order (the tail of
    :func:`nusc_ap_and_errors`, for callers that form the cumulative counts of several matchings at once).

    Args:
        rec: ``(N,)`` recall after each detection (``tp / npos``).
        prec: ``(N,)`` precision after each detection (``tp / (tp + fp)``).
        min_recall: Recall below which nothing is averaged.
        min_precision: Precision subtracted before averaging.

    Returns:
        The AP.
    """
    prec = np.interp(_REC_INTERP, rec, prec, right=0)
    clipped = prec[round(100 * min_recall) + 1 :] - min_precision
    clipped[clipped < 0] = 0
    return float(np.mean(clipped)) / (1.0 - min_precision)


def tp_errors_of_curve(rec: NDArrayFloat, conf: NDArrayFloat, matched: NDArrayInt, errors: NDArrayFloat,
                       weights: NDArrayFloat | None, *, min_recall: float) -> NDArrayFloat:
    """The devkit's ``calc_tp`` of ``K`` error rows at once (the tail of :func:`nusc_ap_and_errors`).

    Args:
        rec: ``(N,)`` recall after each detection, in descending score order.
        conf: ``(N,)`` scores in that order.
        matched: ``(T,)`` positions of the true positives in that order (at least one).
        errors: ``(K, T)`` errors of those true positives (NaN = skip).
        weights: ``(T,)`` weights of their cumulative mean, or ``None`` for the devkit's.
        min_recall: Recall below which nothing is averaged.

    Returns:
        ``(K,)`` mean error of each row over the recall bins above ``min_recall`` (1 where the curve ends
        below it).
    """
    conf_interp = np.interp(_REC_INTERP, rec, conf, right=0)
    match_conf = conf.take(matched)
    first_ind = round(100 * min_recall) + 1
    nonzero = np.nonzero(conf_interp)[0]
    last_ind = int(nonzero[-1]) if len(nonzero) else 0
    out = np.ones(len(errors))
    if last_ind < first_ind:
        return out
    means = _cummean_rows(errors, weights)
    for k in range(len(errors)):
        tmp = means[k]
        curve = np.interp(conf_interp[::-1], match_conf[::-1], tmp[::-1])[::-1]
        out[k] = float(np.mean(curve[first_ind : last_ind + 1]))
    return out
