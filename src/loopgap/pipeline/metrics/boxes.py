"""Kernel input: the boxes of one episode (ground truth or detections), as plain arrays.

Conventions (ARCHITECTURE.md): ego (LiDAR) frame of the box's own frame, x forward, y left, z up; box
``(x, y, z, l, w, h, yaw)`` with z the box centre, l along the heading and yaw counter-clockwise from +x;
velocity over ground in ego axes. The distance to the ego is therefore ``sqrt(x² + y²)`` (BEV), as the
nuScenes devkit's ``ego_dist``.

Classes are small integer codes: the index of the class in ``MetricsConfig.classes`` (default 0 = car,
1 = pedestrian); -1 marks a box of a class that is not evaluated (it is dropped before matching).
:func:`encode_classes` maps names (ours or CARLA's, via ``MetricsConfig.class_aliases``) to codes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from loopgap._typing import NDArrayAny, NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig

__all__ = ["BoxSet", "encode_classes"]


def encode_classes(names: Sequence[str] | NDArrayAny, cfg: MetricsConfig) -> NDArrayInt:
    """Map class names to the integer codes the kernels use.

    Args:
        names: ``(N,)`` class names, e.g. ``"car"``, ``"vehicle"`` (CARLA), ``"walker"`` (CARLA).
        cfg: Metrics configuration: ``class_aliases`` maps a source name to an evaluated class and
            ``classes`` gives the code (index) of each evaluated class. Matching is case-insensitive.

    Returns:
        ``(N,)`` int64 codes; -1 for names that map to no evaluated class.
    """
    aliases = {k.lower(): v for k, v in cfg.class_aliases.items()}
    code_of = {name: i for i, name in enumerate(cfg.classes)}
    lookup = {src: code_of.get(dst, -1) for src, dst in aliases.items()}
    for name, code in code_of.items():
        lookup.setdefault(name.lower(), code)
    arr = np.asarray(names, dtype=object).ravel()
    uniq, inverse = np.unique(arr.astype(str), return_inverse=True)
    codes = np.array([lookup.get(str(u).lower(), -1) for u in uniq], dtype=np.int64)
    return codes[inverse] if len(arr) else np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class BoxSet:
    """All boxes of one episode (every frame), ground truth or detections.

    Attributes:
        frame_idx: ``(N,)`` int64 frame index of each box.
        class_id: ``(N,)`` int64 class code (index into ``MetricsConfig.classes``; -1 = not evaluated).
        boxes: ``(N, 7)`` float64 ``x, y, z, l, w, h, yaw`` in metres and radians, ego frame.
        velocity_mps: ``(N, 2)`` float64 ``vx, vy`` in m/s, ego axes; NaN where unknown (a detector that
            estimates no velocity): such a box's velocity error is NaN and skipped, as in the devkit.
        score: ``(N,)`` float64 confidence (ground truth: 1).
    """

    frame_idx: NDArrayInt
    class_id: NDArrayInt
    boxes: NDArrayFloat
    velocity_mps: NDArrayFloat
    score: NDArrayFloat

    @classmethod
    def create(
        cls,
        frame_idx: object,
        class_id: object,
        boxes: object,
        velocity_mps: object | None = None,
        score: object | None = None,
    ) -> BoxSet:
        """Build and validate a box set.

        Args:
            frame_idx: ``(N,)`` integer frame indices.
            class_id: ``(N,)`` integer class codes (see :func:`encode_classes`).
            boxes: ``(N, 7)`` boxes ``x, y, z, l, w, h, yaw``.
            velocity_mps: ``(N, 2)`` velocities; ``None`` means unknown (all NaN).
            score: ``(N,)`` scores; ``None`` means 1 (ground truth).

        Returns:
            The validated set (float64 / int64 copies).

        Raises:
            ValueError: Wrong shapes, non-finite boxes or scores, negative sizes, non-integer frames.
        """
        b = np.asarray(boxes, dtype=np.float64)
        if b.ndim != 2 or b.shape[1] != 7:
            if b.size == 0:
                b = b.reshape(0, 7)
            else:
                raise ValueError(f"boxes: expected shape (N, 7), got {b.shape}")
        n = b.shape[0]
        f = np.asarray(frame_idx)
        c = np.asarray(class_id)
        if f.shape != (n,) or c.shape != (n,):
            raise ValueError(f"frame_idx and class_id must have shape ({n},), got {f.shape} and {c.shape}")
        if n and (not np.issubdtype(f.dtype, np.integer) or not np.issubdtype(c.dtype, np.integer)):
            raise ValueError("frame_idx and class_id must be integer arrays")
        if not np.isfinite(b).all():
            raise ValueError("boxes must be finite")
        if (b[:, 3:6] < 0).any():
            raise ValueError("box sizes l, w, h must be >= 0")
        v = np.full((n, 2), np.nan) if velocity_mps is None else np.asarray(velocity_mps, dtype=np.float64)
        if v.shape != (n, 2):
            raise ValueError(f"velocity_mps: expected shape ({n}, 2), got {v.shape}")
        s = np.ones(n) if score is None else np.asarray(score, dtype=np.float64)
        if s.shape != (n,):
            raise ValueError(f"score: expected shape ({n},), got {s.shape}")
        if not np.isfinite(s).all():
            raise ValueError("score must be finite")
        return cls(
            frame_idx=f.astype(np.int64, copy=True),
            class_id=c.astype(np.int64, copy=True),
            boxes=b.copy(),
            velocity_mps=v.copy(),
            score=s.copy(),
        )

    @classmethod
    def empty(cls) -> BoxSet:
        """A set with no boxes."""
        return cls.create(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 7)))

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def dist_m(self) -> NDArrayFloat:
        """``(N,)`` BEV distance of each box centre to the ego, in metres (the devkit's ``ego_dist``)."""
        x, y = self.boxes[:, 0], self.boxes[:, 1]
        return np.sqrt(x * x + y * y)

    def take(self, index: NDArrayInt | NDArrayBool) -> BoxSet:
        """The boxes selected by an index array or boolean mask."""
        given = np.asarray(index)
        # One index for the five arrays, and np.take: a boolean mask or fancy index of (N, 7) rows is 2-4x slower.
        idx: NDArrayInt = np.flatnonzero(given) if given.dtype == bool else given.astype(np.intp, copy=False)
        return BoxSet(
            frame_idx=self.frame_idx.take(idx),
            class_id=self.class_id.take(idx),
            boxes=self.boxes.take(idx, axis=0),
            velocity_mps=self.velocity_mps.take(idx, axis=0),
            score=self.score.take(idx),
        )
