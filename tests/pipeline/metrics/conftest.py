"""Shared helpers of the metric tests, exposed as session fixtures.

* ``scene``: seeded random scenes (ground truth plus perturbed detections and false positives).
* ``kitti_ref``: a slow, independent KITTI AP/AOS reference -- per-frame Python loops and shapely polygons,
  following OpenPCDet ``kitti_object_eval_python/eval.py`` (``compute_statistics_jit``, ``get_thresholds``,
  ``eval_class``, ``get_mAP_R40``) line by line for the 3D metric with no ignored boxes.
* ``kitti_ref_curves``: the same reference's enveloped precision and AOS curves (``eval_class``'s
  ``precision`` and ``orientation``), for samplings other than R40.

Both take ``metric="bev"`` for KITTI's BEV metric: the same statistics with ``bev_box_overlap`` (shapely
intersection area of the footprints / union area, :func:`bev_iou`) instead of the 3D IoU.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from shapely.geometry import Polygon

from loopgap.pipeline.metrics import BoxSet

# Per class: typical size (l, w, h).
_SIZES = {0: (4.5, 1.9, 1.6), 1: (0.6, 0.6, 1.8)}


def random_scene(
    seed: int,
    n_frames: int = 6,
    n_objects: int = 8,
    *,
    noise_m: float = 0.4,
    miss_rate: float = 0.2,
    n_fp: int = 3,
    extent_m: float = 60.0,
    classes: tuple[int, ...] = (0, 1),
    nan_velocity_rate: float = 0.1,
) -> tuple[BoxSet, BoxSet]:
    """Ground truth in a square around the ego and detections = perturbed copies plus false positives."""
    rng = np.random.default_rng(seed)
    gt_rows, det_rows = [], []
    for f in range(n_frames):
        cls = rng.choice(classes, n_objects)
        size = np.array([_SIZES[int(c)] for c in cls]).reshape(-1, 3) * rng.uniform(0.8, 1.2, (n_objects, 3))
        xy = rng.uniform(-extent_m, extent_m, (n_objects, 2))
        z = rng.uniform(-0.5, 0.5, n_objects)
        yaw = rng.uniform(-np.pi, np.pi, n_objects)
        vel = rng.normal(0, 3, (n_objects, 2))
        gt = np.c_[np.full(n_objects, f), cls, xy, z, size, yaw, vel, np.ones(n_objects)]
        gt_rows.append(gt)
        keep = rng.random(n_objects) >= miss_rate
        k = int(keep.sum())
        det = gt[keep].copy()
        det[:, 2:4] += rng.normal(0, noise_m, (k, 2))
        det[:, 4] += rng.normal(0, noise_m / 2, k)
        det[:, 5:8] *= rng.uniform(1 - noise_m / 4, 1 + noise_m / 4, (k, 3)).clip(0.05)
        det[:, 8] += rng.normal(0, noise_m, k)
        det[:, 9:11] += rng.normal(0, noise_m, (k, 2))
        det[:, 11] = rng.random(k)
        fp_cls = rng.choice(classes, n_fp)
        fp_size = np.array([_SIZES[int(c)] for c in fp_cls]).reshape(n_fp, 3)
        fp = np.c_[
            np.full(n_fp, f), fp_cls, rng.uniform(-extent_m, extent_m, (n_fp, 2)), np.zeros(n_fp), fp_size,
            rng.uniform(-np.pi, np.pi, n_fp), rng.normal(0, 3, (n_fp, 2)), rng.random(n_fp),
        ]  # fmt: skip
        det = np.vstack([det, fp])
        det = det[rng.permutation(len(det))]
        nan_v = rng.random(len(det)) < nan_velocity_rate
        det[nan_v, 9:11] = np.nan
        det_rows.append(det)
    return _to_boxset(np.vstack(gt_rows)), _to_boxset(np.vstack(det_rows))


def _to_boxset(rows: np.ndarray) -> BoxSet:
    return BoxSet.create(
        rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int64), rows[:, 2:9], rows[:, 9:11], rows[:, 11]
    )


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


def bev_iou(a: np.ndarray, b: np.ndarray) -> float:
    """BEV IoU of two ``(7,)`` boxes: footprint intersection area / union area (z and height ignored)."""
    pa, pb = _polygon(a), _polygon(b)
    inter = pa.intersection(pb).area
    union = pa.area + pb.area - inter
    return inter / union if union > 0 else 0.0


_OVERLAPS = {"3d": iou3d, "bev": bev_iou}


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


def kitti_reference_curves(gt_frames, det_frames, min_overlap: float, num_sample_pts: int = 41, *,
                           metric: str = "3d") -> tuple[np.ndarray, np.ndarray]:
    """The enveloped precision and AOS curves of one class, ``(num_sample_pts,)`` each.

    Args:
        gt_frames: per frame, an ``(G, 7)`` array of ground-truth boxes.
        det_frames: per frame, a tuple ``((D, 7) boxes, (D,) scores)``.
        min_overlap: IoU a match must exceed.
        num_sample_pts: 41.
        metric: ``"3d"`` (3D IoU) or ``"bev"`` (BEV IoU).
    """
    overlap = _OVERLAPS[metric]
    overlaps = []
    for g, (d, _) in zip(gt_frames, det_frames, strict=True):
        ov = [[overlap(d[j], g[i]) for i in range(len(g))] for j in range(len(d))]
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
    return precision, aos


def kitti_reference(gt_frames, det_frames, min_overlap: float, num_sample_pts: int = 41, *,
                    metric: str = "3d") -> tuple[float, float]:
    """AP_R40 and AOS_R40 of one class (arguments as :func:`kitti_reference_curves`)."""
    precision, aos = kitti_reference_curves(gt_frames, det_frames, min_overlap, num_sample_pts, metric=metric)
    return float(precision[1:].sum() / 40), float(aos[1:].sum() / 40)


def per_frame(gt: BoxSet, det: BoxSet, class_id: int) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """One class of a scene as the slow references take it: per frame (of either set), the ground-truth boxes,
    and the detections' boxes with their scores."""
    frames = sorted(set(gt.frame_idx.tolist()) | set(det.frame_idx.tolist()))
    gt_frames = [gt.boxes[(gt.frame_idx == f) & (gt.class_id == class_id)] for f in frames]
    det_frames = []
    for f in frames:
        sel = (det.frame_idx == f) & (det.class_id == class_id)
        det_frames.append((det.boxes[sel], det.score[sel]))
    return gt_frames, det_frames


@pytest.fixture(scope="session")
def class_frames() -> Callable[..., tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]]:
    """The :func:`per_frame` splitter."""
    return per_frame


@pytest.fixture(scope="session")
def scene() -> Callable[..., tuple[BoxSet, BoxSet]]:
    """The :func:`random_scene` generator."""
    return random_scene


@pytest.fixture(scope="session")
def kitti_ref() -> Callable[..., Any]:
    """The :func:`kitti_reference` oracle."""
    return kitti_reference


@pytest.fixture(scope="session")
def kitti_ref_curves() -> Callable[..., Any]:
    """The :func:`kitti_reference_curves` oracle."""
    return kitti_reference_curves
