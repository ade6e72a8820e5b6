"""Multi-object tracker: Hungarian association on BEV centre distance, with the study's speed heuristic.

Per frame (Schreier et al., Sec. 2):

1. Every live track is predicted to the current frame with its constant velocity.
2. Tracks and detections of the same class are associated by the Hungarian algorithm
   (``scipy.optimize.linear_sum_assignment``) on the BEV distance between the predicted and the detected
   centre; pairs farther apart than the class's gate are left unmatched.
3. Unmatched detections start tracks; a track missed in more than ``max_misses`` consecutive frames dies,
   and while it lives unmatched it coasts on its prediction.
4. Speed: "the bounding box centres of the last two timesteps are projected to the ground plane; the L2 norm
   between these points is divided by the timestep length". The velocity direction is that of the same
   displacement. A track observed only once has zero velocity.
5. Only tracks matched in ``min_hits`` consecutive frames (4 in the study) reach the planner; once confirmed,
   a track stays visible while it lives, so a brief miss does not make an object vanish for four frames.

The tracker works in the world frame, so that the ego's own motion does not look like object motion (the
agent knows its pose, as the study's agent does), and reports boxes and velocities in the current ego frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt

__all__ = ["TrackerConfig", "Tracker", "Tracks", "ego_to_world", "world_to_ego", "wrap_angle"]

#: Cost given to forbidden pairs (other class, beyond the gate); larger than any real distance.
_FORBIDDEN = 1e6


def wrap_angle(a: NDArrayFloat) -> NDArrayFloat:
    """Angles wrapped to (-pi, pi]."""
    w = np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def ego_to_world(boxes: NDArrayFloat, pose: tuple[float, float, float]) -> NDArrayFloat:
    """Boxes from the ego frame to the world frame.

    Args:
        boxes: ``(N, 7)`` in the ego frame.
        pose: Ego pose ``(x_m, y_m, yaw_rad)`` in the world frame.

    Returns:
        ``(N, 7)`` in the world frame.
    """
    x0, y0, yaw0 = pose
    c, s = np.cos(yaw0), np.sin(yaw0)
    out = np.array(boxes, dtype=np.float64, copy=True)
    out[:, 0] = x0 + c * boxes[:, 0] - s * boxes[:, 1]
    out[:, 1] = y0 + s * boxes[:, 0] + c * boxes[:, 1]
    out[:, 6] = wrap_angle(boxes[:, 6] + yaw0)
    return out


def world_to_ego(boxes: NDArrayFloat, pose: tuple[float, float, float]) -> NDArrayFloat:
    """Inverse of :func:`ego_to_world`."""
    x0, y0, yaw0 = pose
    c, s = np.cos(yaw0), np.sin(yaw0)
    dx = boxes[:, 0] - x0
    dy = boxes[:, 1] - y0
    out = np.array(boxes, dtype=np.float64, copy=True)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 6] = wrap_angle(boxes[:, 6] - yaw0)
    return out


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings.

    Attributes:
        gate_m: Per class code (0 car, 1 pedestrian), the largest centre distance of an association, in m.
        max_misses: A track missed in more consecutive frames than this dies.
        min_hits: Consecutive matched frames before a track reaches the planner (the study: 4).
    """

    gate_m: tuple[float, ...] = (3.0, 1.5)
    max_misses: int = 2
    min_hits: int = 4


@dataclass(frozen=True)
class Tracks:
    """The tracks of one frame, in the ego frame of that frame.

    Attributes:
        track_ids: ``(T,)`` track ids.
        classes: ``(T,)`` class codes.
        boxes: ``(T, 7)`` boxes (the matched detection, or the prediction while coasting).
        velocities: ``(T, 2)`` velocity over ground in ego axes, m/s.
        ages: ``(T,)`` frames since birth.
        hits: ``(T,)`` consecutive matched frames (0 while coasting).
        confirmed: ``(T,)`` the track passed the consecutive-hits rule (what the planner sees).
    """

    track_ids: NDArrayInt
    classes: NDArrayInt
    boxes: NDArrayFloat
    velocities: NDArrayFloat
    ages: NDArrayInt
    hits: NDArrayInt
    confirmed: NDArrayBool

    def select(self, mask: NDArrayBool) -> Tracks:
        """The subset of tracks under ``mask``."""
        return Tracks(self.track_ids[mask], self.classes[mask], self.boxes[mask], self.velocities[mask],
                      self.ages[mask], self.hits[mask], self.confirmed[mask])


class Tracker:
    """Tracks of one scene (one episode); call :meth:`update` once per frame.

    Args:
        cfg: Settings.
        dt_s: Time between frames.
    """

    def __init__(self, cfg: TrackerConfig, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.cfg = cfg
        self.dt_s = float(dt_s)
        self._gate = np.asarray(cfg.gate_m, dtype=np.float64)
        self._next_id = 0
        self._ids = np.zeros(0, dtype=np.int64)
        self._cls = np.zeros(0, dtype=np.int64)
        self._box = np.zeros((0, 7))  # world frame, last observation (or prediction while coasting)
        self._last_xy = np.zeros((0, 2))  # last observed centre
        self._gap = np.zeros(0, dtype=np.int64)  # frames since the last observation
        self._vel = np.zeros((0, 2))  # world axes
        self._age = np.zeros(0, dtype=np.int64)
        self._hits = np.zeros(0, dtype=np.int64)
        self._confirmed = np.zeros(0, dtype=bool)

    def update(
        self, boxes: NDArrayFloat, classes: NDArrayInt, pose: tuple[float, float, float]
    ) -> Tracks:
        """Advance one frame with this frame's detections.

        Args:
            boxes: ``(N, 7)`` detections in the ego frame (after post-processing).
            classes: ``(N,)`` class codes (indices into ``cfg.gate_m``).
            pose: Ego pose ``(x_m, y_m, yaw_rad)`` in the world frame at this frame.

        Returns:
            Every live track after the update (confirmed or not), sorted by id.
        """
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        classes = np.asarray(classes, dtype=np.int64).reshape(-1)
        det = ego_to_world(boxes, pose)
        n_trk, n_det = self._ids.size, det.shape[0]
        # Constant-velocity prediction from the last observation to this frame.
        pred_xy = self._last_xy + self._vel * ((self._gap + 1) * self.dt_s)[:, None]
        rows = np.zeros(0, dtype=np.int64)
        cols = np.zeros(0, dtype=np.int64)
        if n_trk and n_det:
            dist = np.hypot(pred_xy[:, None, 0] - det[None, :, 0], pred_xy[:, None, 1] - det[None, :, 1])
            same = self._cls[:, None] == classes[None, :]
            gate = self._gate[np.clip(classes, 0, self._gate.size - 1)][None, :]
            allowed = same & (dist <= gate)
            cost = np.where(allowed, dist, _FORBIDDEN)
            r, c = linear_sum_assignment(cost)
            ok = allowed[r, c]
            rows, cols = r[ok], c[ok]
        matched_trk = np.zeros(n_trk, dtype=bool)
        matched_trk[rows] = True
        matched_det = np.zeros(n_det, dtype=bool)
        matched_det[cols] = True

        # Matched tracks: the speed heuristic over the last two observed centres.
        new_xy = det[cols, :2]
        elapsed = (self._gap[rows] + 1) * self.dt_s
        self._vel[rows] = (new_xy - self._last_xy[rows]) / elapsed[:, None]
        self._last_xy[rows] = new_xy
        self._box[rows] = det[cols]
        self._gap[rows] = 0
        self._hits[rows] += 1
        # Unmatched tracks coast.
        miss = ~matched_trk
        self._gap[miss] += 1
        self._hits[miss] = 0
        self._box[miss, :2] = pred_xy[miss]
        self._age += 1
        self._confirmed |= self._hits >= self.cfg.min_hits
        alive = self._gap <= self.cfg.max_misses
        self._keep(alive)

        # Births.
        born = np.flatnonzero(~matched_det)
        k = born.size
        if k:
            self._ids = np.concatenate([self._ids, self._next_id + np.arange(k, dtype=np.int64)])
            self._next_id += k
            self._cls = np.concatenate([self._cls, classes[born]])
            self._box = np.concatenate([self._box, det[born]])
            self._last_xy = np.concatenate([self._last_xy, det[born, :2]])
            self._gap = np.concatenate([self._gap, np.zeros(k, dtype=np.int64)])
            self._vel = np.concatenate([self._vel, np.zeros((k, 2))])
            self._age = np.concatenate([self._age, np.zeros(k, dtype=np.int64)])
            self._hits = np.concatenate([self._hits, np.ones(k, dtype=np.int64)])
            self._confirmed = np.concatenate([self._confirmed, np.full(k, self.cfg.min_hits <= 1)])
        return self._current(pose)

    def _keep(self, mask: NDArrayBool) -> None:
        self._ids, self._cls, self._box = self._ids[mask], self._cls[mask], self._box[mask]
        self._last_xy, self._gap, self._vel = self._last_xy[mask], self._gap[mask], self._vel[mask]
        self._age, self._hits, self._confirmed = self._age[mask], self._hits[mask], self._confirmed[mask]

    def _current(self, pose: tuple[float, float, float]) -> Tracks:
        boxes = world_to_ego(self._box, pose)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        vel = np.stack([c * self._vel[:, 0] + s * self._vel[:, 1], -s * self._vel[:, 0] + c * self._vel[:, 1]],
                       axis=1) if self._ids.size else np.zeros((0, 2))
        return Tracks(self._ids.copy(), self._cls.copy(), boxes, vel, self._age.copy(), self._hits.copy(),
                      self._confirmed.copy())
