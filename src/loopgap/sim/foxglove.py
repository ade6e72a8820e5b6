"""``foxglove.SceneUpdate`` (JSON encoding) of a frame: ground truth, detections and the ego as cubes.

Open a log in Foxglove, add a 3D panel and select ``/foxglove/scene``: ground truth is green, detections
are red and the ego is blue, all in the ``ego`` frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from loopgap._typing import NDArrayFloat

__all__ = ["scene_update"]

_GREEN = {"r": 0.1, "g": 0.8, "b": 0.2, "a": 0.5}
_RED = {"r": 0.9, "g": 0.1, "b": 0.1, "a": 0.4}
_BLUE = {"r": 0.2, "g": 0.4, "b": 1.0, "a": 0.7}


def _cubes(boxes: NDArrayFloat, color: dict[str, float]) -> list[dict[str, Any]]:
    half = 0.5 * boxes[:, 6]
    rows = zip(boxes[:, 0].tolist(), boxes[:, 1].tolist(), boxes[:, 2].tolist(), boxes[:, 3].tolist(),
               boxes[:, 4].tolist(), boxes[:, 5].tolist(), np.sin(half).tolist(), np.cos(half).tolist(), strict=True)
    return [{"pose": {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": qz, "w": qw}},
             "size": {"x": sl, "y": sw, "z": sh}, "color": color} for x, y, z, sl, sw, sh, qz, qw in rows]


def _entity(ts_ns: int, name: str, cubes: list[dict[str, Any]]) -> dict[str, Any]:
    return {"timestamp": {"sec": ts_ns // 1_000_000_000, "nsec": ts_ns % 1_000_000_000}, "frame_id": "ego",
            "id": name, "lifetime": {"sec": 0, "nsec": 200_000_000}, "frame_locked": False, "metadata": [],
            "arrows": [], "cubes": cubes, "spheres": [], "cylinders": [], "lines": [], "triangles": [],
            "texts": [], "models": []}


def scene_update(ts_ns: int, gt: NDArrayFloat, det: NDArrayFloat, ego_centre_x_m: float, ego_length_m: float,
                 ego_width_m: float, ego_height_m: float) -> dict[str, Any]:
    """The SceneUpdate of one frame.

    Args:
        ts_ns: Frame time.
        gt: ``(N, 7)`` ground-truth boxes (ego frame).
        det: ``(D, 7)`` detections after NMS.
        ego_centre_x_m: Ego box centre ahead of the frame origin.
        ego_length_m: Ego box length.
        ego_width_m: Ego box width.
        ego_height_m: Ego box height.

    Returns:
        A JSON-ready ``foxglove.SceneUpdate``.
    """
    ego = np.array([[ego_centre_x_m, 0.0, 0.5 * ego_height_m, ego_length_m, ego_width_m, ego_height_m, 0.0]])
    return {"deletions": [], "entities": [_entity(ts_ns, "ground_truth", _cubes(gt, _GREEN)),
                                          _entity(ts_ns, "detections", _cubes(det, _RED)),
                                          _entity(ts_ns, "ego", _cubes(ego, _BLUE))]}
