"""A slow, independent KITTI AP/AOS reference: per-frame Python loops and shapely polygons.

It follows OpenPCDet ``kitti_object_eval_python/eval.py`` line by line (``compute_statistics_jit``,
``get_thresholds``, ``eval_class``, ``get_mAP_R40``) for the 3D metric, with no ignored boxes, and computes the
3D IoU with shapely instead of loopgap.geometry.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import Polygon


def _polygon(box: np.ndarray) -> Polygon:
    x, y, _, length, width, _, yaw = box
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    pts = [(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
    return Polygon(pts)


def iou3d(a: np.ndarray, b: np.ndarray) -> float:
    inter_bev = _polygon(a).intersection(_polygon(b)).area
    top = min(a[2] + a[5] / 2, b[2] + b[5] / 2)
    bottom = max(a[2] - a[5] / 2, b[2] - b[5] / 2)
    inter = inter_bev * max(0.0, top - bottom)
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return inter / union if union > 0 else 0.0


def _statistics(overlaps, gt_yaw, dt_yaw, dt_scores, min_overlap, thresh, compute_fp):
    n_det, n_gt = overlaps.shape
    assigned = [False] * n_det
    ignored_threshold = [compute_fp and dt_scores[j] < thresh for j in range(n_det)]
    no_detection = -10000000
    tp = fp = fn = 0
    similarity = 0.0
    thresholds = []
    for i in range(n_gt):
        det_idx = -1
        valid_detection = no_detection
        max_overlap = 0
        for j in range(n_det):
            if assigned[j] or ignored_threshold[j]:
                continue
            overlap = overlaps[j, i]
            if not compute_fp and overlap > min_overlap and dt_scores[j] > valid_detection:
                det_idx = j
                valid_detection = dt_scores[j]
            elif compute_fp and overlap > min_overlap and overlap > max_overlap:
                max_overlap = overlap
                det_idx = j
                valid_detection = 1
        if valid_detection == no_detection:
            fn += 1
        else:
            tp += 1
            thresholds.append(dt_scores[det_idx])
            similarity += (1.0 + np.cos(gt_yaw[i] - dt_yaw[det_idx])) / 2.0
            assigned[det_idx] = True
    if compute_fp:
        fp = sum(1 for j in range(n_det) if not (assigned[j] or ignored_threshold[j]))
    return tp, fp, fn, similarity, thresholds


def _get_thresholds(scores, num_gt, num_sample_pts=41):
    scores = sorted(scores)[::-1]
    current_recall = 0
    thresholds = []
    for i, score in enumerate(scores):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < len(scores) - 1 else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < len(scores) - 1:
            continue
        thresholds.append(score)
        current_recall += 1 / (num_sample_pts - 1.0)
    return thresholds


def kitti_reference(gt_frames, det_frames, min_overlap: float, num_sample_pts: int = 41) -> tuple[float, float]:
    """AP_R40 and AOS_R40 of one class.

    Args:
        gt_frames: per frame, an ``(G, 7)`` array of ground-truth boxes.
        det_frames: per frame, a tuple ``((D, 7) boxes, (D,) scores)``.
        min_overlap: 3D IoU a match must exceed.
        num_sample_pts: 41.
    """
    overlaps = []
    for g, (d, _) in zip(gt_frames, det_frames, strict=True):
        ov = [[iou3d(d[j], g[i]) for i in range(len(g))] for j in range(len(d))]
        overlaps.append(np.array(ov).reshape(len(d), len(g)))
    num_gt = sum(len(g) for g in gt_frames)
    scores = []
    for ov, g, (d, s) in zip(overlaps, gt_frames, det_frames, strict=True):
        scores += _statistics(ov, g[:, 6], d[:, 6], s, min_overlap, 0.0, False)[4]
    thresholds = _get_thresholds(scores, num_gt, num_sample_pts) if num_gt else []
    pr = np.zeros((len(thresholds), 4))
    for ov, g, (d, s) in zip(overlaps, gt_frames, det_frames, strict=True):
        for t, thresh in enumerate(thresholds):
            tp, fp, fn, sim, _ = _statistics(ov, g[:, 6], d[:, 6], s, min_overlap, thresh, True)
            pr[t] += (tp, fp, fn, sim)
    precision = np.zeros(num_sample_pts)
    aos = np.zeros(num_sample_pts)
    for i in range(len(thresholds)):
        precision[i] = pr[i, 0] / (pr[i, 0] + pr[i, 1])
        aos[i] = pr[i, 3] / (pr[i, 0] + pr[i, 1])
    for i in range(len(thresholds)):
        precision[i] = np.max(precision[i:])
        aos[i] = np.max(aos[i:])
    return float(precision[1:].sum() / 40), float(aos[1:].sum() / 40)
