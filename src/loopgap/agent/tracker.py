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
from loopgap.geometry import ego_to_world_boxes, world_to_ego_boxes, world_to_ego_velocities

__all__ = ["TrackerConfig", "Tracker", "Tracks"]

#: Cost given to forbidden pairs (other class, beyond the gate); larger than any real distance.
_FORBIDDEN = 1e6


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

    def select(self, mask: NDArrayBool | slice) -> Tracks:
        """The subset of tracks under ``mask`` (a boolean mask, index array or slice)."""
        return Tracks(self.track_ids[mask], self.classes[mask], self.boxes[mask], self.velocities[mask],
                      self.ages[mask], self.hits[mask], self.confirmed[mask])


# Columns of the tracker's state matrix (one row per live track; world frame).
_ID, _CLS, _BOX, _LAST, _GAP, _VEL, _AGE, _HITS, _CONF, _SCENE = 0, 1, 2, 9, 11, 12, 14, 15, 16, 17
_NCOL = 18
_EMPTY_INT = np.zeros(0, dtype=np.int64)


class Tracker:
    """Tracks of one or many independent scenes (episodes); call :meth:`update` (one scene) or
    :meth:`update_batch` (many) once per frame.

    The state is one float matrix, a row per live track (id, class, world box, last observed centre, frames
    since that observation, world velocity, age, consecutive hits, confirmed, scene), sorted by scene and
    id. A frame is a handful of array operations over every track of every scene; only the Hungarian
    assignment runs per scene, on that scene's block, so a scene's tracks do not depend on the other scenes.

    Args:
        cfg: Settings.
        dt_s: Time between frames.
        n_scenes: Number of independent scenes.

    Attributes:
        last_detection_velocity_mps: ``(D, 2)`` after :meth:`update_batch_flat`: per detection of that call,
            the velocity of the track it updated, in its own ego axes; NaN for a detection that started a track.
    """

    def __init__(self, cfg: TrackerConfig, dt_s: float, n_scenes: int = 1) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.cfg = cfg
        self.dt_s = float(dt_s)
        self._gate = np.asarray(cfg.gate_m, dtype=np.float64)
        self._next_id = np.zeros(n_scenes, dtype=np.int64)
        self._s = np.zeros((0, _NCOL))
        self.last_detection_velocity_mps = np.zeros((0, 2))

    def update(self, boxes: NDArrayFloat, classes: NDArrayInt, pose: tuple[float, float, float]) -> Tracks:
        """Advance scene 0 by one frame.

        Args:
            boxes: ``(N, 7)`` detections in the ego frame (after post-processing).
            classes: ``(N,)`` class codes (indices into ``cfg.gate_m``).
            pose: Ego pose ``(x_m, y_m, yaw_rad)`` in the world frame at this frame.

        Returns:
            Every live track after the update (confirmed or not), sorted by id.
        """
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        classes = np.asarray(classes, dtype=np.int64).reshape(-1)
        poses = np.asarray(pose, dtype=np.float64).reshape(1, 3)
        return self.update_batch(boxes, classes, np.zeros(boxes.shape[0], dtype=np.int64),
                                 np.zeros(1, dtype=np.int64), poses)[0]

    def drop(self, scene: int) -> None:
        """Forget every track of a scene (its episode ended)."""
        self._s = self._s[self._s[:, _SCENE] != scene]

    def update_batch(self, boxes: NDArrayFloat, classes: NDArrayInt, scene: NDArrayInt, scenes: NDArrayInt,
                     poses: NDArrayFloat) -> list[Tracks]:
        """Advance the scenes ``scenes`` by one frame; arguments as :meth:`update_batch_flat`.

        Returns:
            Per scene of ``scenes``, every live track after the update, sorted by id.
        """
        flat, slot = self.update_batch_flat(boxes, classes, scene, scenes, poses)
        bounds = np.searchsorted(slot, np.arange(np.asarray(scenes).size + 1))
        return [flat.select(slice(a, b)) for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)]

    def update_batch_flat(self, boxes: NDArrayFloat, classes: NDArrayInt, scene: NDArrayInt, scenes: NDArrayInt,
                          poses: NDArrayFloat) -> tuple[Tracks, NDArrayInt]:
        """Advance the scenes ``scenes`` by one frame.

        Args:
            boxes: ``(D, 7)`` detections of those scenes, each in its own ego frame, sorted by scene.
            classes: ``(D,)`` class codes.
            scene: ``(D,)`` scene of each detection (a value of ``scenes``).
            scenes: ``(S,)`` the scenes that advance, ascending; the others are left alone.
            poses: ``(S, 3)`` ego pose ``(x, y, yaw)`` of each of them in the world frame.

        Returns:
            The live tracks of all ``scenes`` after the update, concatenated (sorted by scene, then id), and
            ``(T,)`` the position in ``scenes`` of each track's scene.
        """
        scenes = np.asarray(scenes, dtype=np.int64)
        slot = np.full(self._next_id.size, -1, dtype=np.int64)
        slot[scenes] = np.arange(scenes.size)
        d_slot = slot[scene]
        det = ego_to_world_boxes(boxes, poses[d_slot])
        st = self._s
        r_slot = slot[st[:, _SCENE].astype(np.int64)]
        upd = r_slot >= 0
        n_det = det.shape[0]
        # Constant-velocity prediction from the last observation to this frame.
        elapsed = (st[:, _GAP] + 1.0) * self.dt_s
        pred_xy = st[:, _LAST:_LAST + 2] + st[:, _VEL:_VEL + 2] * elapsed[:, None]
        rows, cols = _EMPTY_INT, _EMPTY_INT
        if upd.any() and n_det:
            dist = np.hypot(pred_xy[:, None, 0] - det[None, :, 0], pred_xy[:, None, 1] - det[None, :, 1])
            gate = self._gate[np.clip(classes, 0, self._gate.size - 1)]
            allowed = ((r_slot[:, None] == d_slot[None, :]) & (st[:, _CLS, None] == classes[None, :])
                       & (dist <= gate[None, :]))
            r_all, c_all = [], []
            # Rows and detections are sorted by scene, so each scene is one block of the matrix.
            scene_col = st[:, _SCENE]
            r0s, r1s = np.searchsorted(scene_col, scenes, "left"), np.searchsorted(scene_col, scenes, "right")
            c0s, c1s = np.searchsorted(scene, scenes, "left"), np.searchsorted(scene, scenes, "right")
            has = np.zeros(scenes.size, dtype=bool)
            has[d_slot[allowed.any(axis=0)]] = True
            for k in np.flatnonzero(has).tolist():
                r0, r1, c0, c1 = r0s[k], r1s[k], c0s[k], c1s[k]
                block = allowed[r0:r1, c0:c1]
                r, c = linear_sum_assignment(np.where(block, dist[r0:r1, c0:c1], _FORBIDDEN))
                ok = block[r, c]
                r_all.append(r[ok] + r0)
                c_all.append(c[ok] + c0)
            if r_all:
                rows, cols = np.concatenate(r_all), np.concatenate(c_all)
        matched_det = np.zeros(n_det, dtype=bool)
        matched_det[cols] = True
        miss = upd.copy()
        miss[rows] = False
        # Matched tracks: the speed heuristic over the last two observed centres.
        st[rows, _VEL:_VEL + 2] = (det[cols, :2] - st[rows, _LAST:_LAST + 2]) / elapsed[rows, None]
        # Each detection's velocity is that of the track it updated (the study's AVE needs detection
        # velocities, and its detectors have no velocity head); a detection that starts a track has none yet.
        det_vel = np.full((n_det, 2), np.nan)
        det_vel[cols] = st[rows, _VEL:_VEL + 2]
        self.last_detection_velocity_mps = world_to_ego_velocities(det_vel, poses[d_slot])
        st[rows, _LAST:_LAST + 2] = det[cols, :2]
        st[rows, _BOX:_BOX + 7] = det[cols]
        st[upd, _GAP] += 1.0
        st[rows, _GAP] = 0.0
        st[rows, _HITS] += 1.0
        # Unmatched tracks coast on their prediction.
        st[miss, _HITS] = 0.0
        st[miss, _BOX:_BOX + 2] = pred_xy[miss]
        st[upd, _AGE] += 1.0
        st[:, _CONF] = np.maximum(st[:, _CONF], st[:, _HITS] >= self.cfg.min_hits)
        st = st[st[:, _GAP] <= self.cfg.max_misses]
        born = np.flatnonzero(~matched_det)
        if born.size:
            b_scene = np.asarray(scene)[born]
            rank = np.arange(born.size) - np.searchsorted(b_scene, b_scene, side="left")
            new = np.zeros((born.size, _NCOL))
            new[:, _ID] = self._next_id[b_scene] + rank
            np.add.at(self._next_id, b_scene, 1)
            new[:, _CLS] = classes[born]
            new[:, _BOX:_BOX + 7] = det[born]
            new[:, _LAST:_LAST + 2] = det[born, :2]
            new[:, _HITS] = 1.0
            new[:, _CONF] = float(self.cfg.min_hits <= 1)
            new[:, _SCENE] = b_scene
            st = np.concatenate([st, new])
            st = st[np.argsort(st[:, _SCENE], kind="stable")]
        self._s = st
        return self._current(scenes, poses)

    def _current(self, scenes: NDArrayInt, poses: NDArrayFloat) -> tuple[Tracks, NDArrayInt]:
        st = self._s
        slot = np.full(self._next_id.size, -1, dtype=np.int64)
        slot[scenes] = np.arange(scenes.size)
        r_slot = slot[st[:, _SCENE].astype(np.int64)]
        sel = r_slot >= 0
        st, r_slot = st[sel], r_slot[sel]
        pose = poses[r_slot]
        boxes = world_to_ego_boxes(st[:, _BOX:_BOX + 7], pose)
        vel = world_to_ego_velocities(st[:, _VEL:_VEL + 2], pose)
        ids, cls = st[:, _ID].astype(np.int64), st[:, _CLS].astype(np.int64)
        age, hits, conf = st[:, _AGE].astype(np.int64), st[:, _HITS].astype(np.int64), st[:, _CONF] > 0
        return Tracks(ids, cls, boxes, vel, age, hits, conf), r_slot

