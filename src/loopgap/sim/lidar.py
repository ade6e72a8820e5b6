"""A synthetic LiDAR cloud: points on the sensor-facing faces of the ground-truth boxes, plus ground rings.

It is not a sensor model; it exists so that logs carry a realistic heavy topic (``/lidar/points``) and ingest
can prove that it skips it. Point density falls with the square of the range, as a spinning LiDAR's does.
"""

from __future__ import annotations

import numpy as np

from loopgap._typing import NDArrayFloat

__all__ = ["synth_cloud"]

#: Ground rings (one per laser of a 32-beam sensor hitting the ground) and points per ring.
_RINGS_M = np.geomspace(3.0, 60.0, 16)
_RING_POINTS = 360
#: Points on a box face at 10 m.
_POINTS_AT_10M = 200.0
_SENSOR_Z_M = 1.8


def synth_cloud(boxes: NDArrayFloat, rng: np.random.Generator) -> NDArrayFloat:
    """Points ``(P, 4)`` x, y, z, intensity in the ego frame for ``(N, 7)`` boxes.

    Args:
        boxes: Ground-truth boxes in the ego frame (z = centre).
        rng: The episode's LiDAR generator (separate from the detector's, so ``--lidar`` changes nothing else).

    Returns:
        ``(P, 4)`` float64 points.
    """
    ang = np.linspace(-np.pi, np.pi, _RING_POINTS, endpoint=False)
    rr, aa = np.meshgrid(_RINGS_M, ang, indexing="ij")
    rr = rr * (1.0 + 0.01 * rng.standard_normal(rr.shape))
    ground = np.stack([rr.ravel() * np.cos(aa.ravel()), rr.ravel() * np.sin(aa.ravel()),
                       np.full(rr.size, -_SENSOR_Z_M + 0.02) + 0.02 * rng.standard_normal(rr.size),
                       np.full(rr.size, 0.1)], axis=1)
    if boxes.shape[0] == 0:
        return ground
    d = np.maximum(np.hypot(boxes[:, 0], boxes[:, 1]), 1.0)
    n_pts = np.clip((_POINTS_AT_10M * (10.0 / d) ** 2).astype(np.int64), 4, 2000)
    owner = np.repeat(np.arange(boxes.shape[0]), n_pts)
    b = boxes[owner]
    # Pick the face (front/back across the length, or a side) that faces the sensor, then a point on it.
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    to_sensor_x = -(c * b[:, 0] + s * b[:, 1])
    to_sensor_y = -(-s * b[:, 0] + c * b[:, 1])
    use_end = rng.random(owner.size) < np.abs(to_sensor_x) / (np.abs(to_sensor_x) + np.abs(to_sensor_y) + 1e-9)
    u = rng.uniform(-0.5, 0.5, owner.size)
    lx = np.where(use_end, 0.5 * np.sign(to_sensor_x), u) * b[:, 3]
    ly = np.where(use_end, u, 0.5 * np.sign(to_sensor_y)) * b[:, 4]
    lz = rng.uniform(-0.5, 0.5, owner.size) * b[:, 5]
    pts = np.stack([b[:, 0] + c * lx - s * ly, b[:, 1] + s * lx + c * ly, b[:, 2] + lz - _SENSOR_Z_M,
                    rng.uniform(0.2, 0.9, owner.size)], axis=1)
    return np.concatenate([ground, pts])
