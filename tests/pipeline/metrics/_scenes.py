"""Seeded random scenes for the metric tests (ground truth plus noisy detections)."""

from __future__ import annotations

import numpy as np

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
        size = np.array([_SIZES[int(c)] for c in cls]) * rng.uniform(0.8, 1.2, (n_objects, 3))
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
