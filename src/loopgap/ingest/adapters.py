"""Adapters: box topics of logs not written by loopgap, mapped onto the base tables.

``[ingest] adapter_topics`` in ``loopgap.toml`` names the topics that fill the ``detections``, ``ground_truth``
and ``tracks`` tables::

    [ingest]
    adapter_topics = { detections = "/perception/scene", ground_truth = "/gt/scene" }

Supported encodings:

* Foxglove ``foxglove.SceneUpdate``, protobuf (mcap-protobuf-support, foxglove-schemas-protobuf) or JSON:
  every cube of every entity is a box (centre = pose position, size = (length, width, height), yaw from the
  orientation quaternion). Class, score, id and velocity come from the entity's metadata keys ``class`` (or
  ``category``, ``label``), ``score``, ``id`` (else the entity id) and ``vx_mps``/``vy_mps``.
* ROS 2 ``vision_msgs/msg/Detection3DArray`` (CDR, mcap-ros2-support): ``bbox.center`` and ``bbox.size``;
  class and score from the highest-scoring ``results[].hypothesis``; id from ``id``.

Boxes are taken to be in the ego frame (the entity or header ``frame_id`` is not transformed). Classes map
through CARLA's names (``vehicle`` -> car, ``walker`` -> pedestrian, case-insensitive); boxes of other
classes are dropped. These decoders build one Python object per message (protobuf and CDR have no columnar
path); the per-box values are gathered into lists and converted to arrays once per topic.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

import numpy as np
import orjson
import pyarrow as pa

from loopgap.errors import CorruptLogError
from loopgap.logs.contract import CARLA_CLASS_MAP, CLASSES

_CLASS = {**{k: k for k in CLASSES}, **CARLA_CLASS_MAP, "vehicle.car": "car", "person": "pedestrian"}

Adapter = Callable[[list[bytes], bytes, str, np.ndarray, np.ndarray, str], tuple[pa.Table, np.ndarray]]


def adapter_for(schema_name: str, message_encoding: str, path: str, topic: str) -> str:
    """The adapter name for a channel.

    Raises:
        CorruptLogError: No adapter for this schema and encoding.
    """
    if schema_name == "foxglove.SceneUpdate" and message_encoding in ("protobuf", "json"):
        return f"foxglove-{message_encoding}"
    if schema_name == "vision_msgs/msg/Detection3DArray" and message_encoding == "cdr":
        return "ros2-detection3d"
    raise CorruptLogError(path, f"topic {topic}: no adapter for schema {schema_name!r} in encoding "
                          f"{message_encoding!r} (supported: foxglove.SceneUpdate protobuf/json, "
                          "vision_msgs/msg/Detection3DArray cdr)")


class _Boxes:
    """Per-box values gathered while walking decoded messages."""

    def __init__(self) -> None:
        self.msg: list[int] = []
        self.cls: list[str] = []
        self.pos: list[tuple[float, float, float]] = []
        self.quat: list[tuple[float, float, float, float]] = []
        self.size: list[tuple[float, float, float]] = []
        self.score: list[float] = []
        self.ids: list[int] = []
        self.vel: list[tuple[float, float]] = []

    def add(self, i: int, cls: str, pos: Any, quat: Any, size: Any, score: float, ident: int,
            vel: tuple[float, float]) -> None:
        mapped = _CLASS.get(cls.strip().lower())
        if mapped is None:
            return
        self.msg.append(i)
        self.cls.append(mapped)
        self.pos.append(pos)
        self.quat.append(quat)
        self.size.append(size)
        self.score.append(score)
        self.ids.append(ident)
        self.vel.append(vel)

    def table(self, n_msgs: int, times: np.ndarray, frames: np.ndarray, table: str) -> tuple[pa.Table, np.ndarray]:
        msg = np.asarray(self.msg, dtype=np.int64)
        pos = np.asarray(self.pos, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(self.quat, dtype=np.float64).reshape(-1, 4)  # x, y, z, w
        size = np.asarray(self.size, dtype=np.float64).reshape(-1, 3)
        vel = np.asarray(self.vel, dtype=np.float64).reshape(-1, 2)
        yaw = np.arctan2(2 * (q[:, 3] * q[:, 2] + q[:, 0] * q[:, 1]), 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2))
        cols: dict[str, Any] = {"frame_idx": pa.array(frames[msg]), "timestamp_ns": pa.array(times[msg])}
        if table == "ground_truth":
            cols["id"] = pa.array(np.asarray(self.ids, dtype=np.int64))
        if table == "tracks":
            cols["track_id"] = pa.array(np.asarray(self.ids, dtype=np.int64))
        cols |= {"class": pa.array(self.cls, pa.string()), "x_m": pos[:, 0], "y_m": pos[:, 1], "z_m": pos[:, 2],
                 "length_m": size[:, 0], "width_m": size[:, 1], "height_m": size[:, 2], "yaw_rad": yaw,
                 "vx_mps": pa.array(vel[:, 0], from_pandas=True), "vy_mps": pa.array(vel[:, 1], from_pandas=True)}
        if table == "detections":
            cols["score"] = np.asarray(self.score, dtype=np.float64)
        if table == "tracks":
            cols["age"] = pa.array(np.zeros(msg.size, dtype=np.int64))
            cols["hits"] = pa.array(np.zeros(msg.size, dtype=np.int64))
        lengths = np.bincount(msg, minlength=n_msgs).astype(np.int64)
        return pa.table(cols), lengths


def _meta_float(meta: dict[str, str], key: str, default: float) -> float:
    try:
        return float(meta[key])
    except (KeyError, ValueError):
        return default


def _meta_int(meta: dict[str, str], key: str, fallback: str) -> int:
    for text in (meta.get(key, ""), fallback):
        try:
            return int(text)
        except ValueError:
            continue
    # A non-numeric id gets a stable number (Python's hash() is salted per process).
    return int(hashlib.sha1(fallback.encode()).hexdigest()[:15], 16)


def _entity_fields(meta: dict[str, str], entity_id: str) -> tuple[str, float, int, tuple[float, float]]:
    cls = meta.get("class") or meta.get("category") or meta.get("label") or ""
    vel = (_meta_float(meta, "vx_mps", np.nan), _meta_float(meta, "vy_mps", np.nan))
    return cls, _meta_float(meta, "score", 1.0), _meta_int(meta, "id", entity_id), vel


def foxglove_protobuf(payloads: list[bytes], schema_data: bytes, schema_name: str, times: np.ndarray,
                      frames: np.ndarray, table: str) -> tuple[pa.Table, np.ndarray]:
    """Foxglove SceneUpdate (protobuf) to box rows; returns the rows and the boxes per message."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    boxes = _Boxes()
    for i, data in enumerate(payloads):
        msg = SceneUpdate()
        msg.ParseFromString(data)
        for ent in msg.entities:
            cls, score, ident, vel = _entity_fields({kv.key: kv.value for kv in ent.metadata}, ent.id)
            for cube in ent.cubes:
                p, o, s = cube.pose.position, cube.pose.orientation, cube.size
                boxes.add(i, cls, (p.x, p.y, p.z), (o.x, o.y, o.z, o.w), (s.x, s.y, s.z), score, ident, vel)
    return boxes.table(len(payloads), times, frames, table)


def _xyz(d: dict[str, Any], keys: str = "xyz", default: float = 0.0) -> tuple[float, ...]:
    return tuple(float(d.get(k, default)) for k in keys)


def foxglove_json(payloads: list[bytes], schema_data: bytes, schema_name: str, times: np.ndarray,
                  frames: np.ndarray, table: str) -> tuple[pa.Table, np.ndarray]:
    """Foxglove SceneUpdate (JSON encoding) to box rows."""
    boxes = _Boxes()
    for i, data in enumerate(payloads):
        msg = orjson.loads(data)
        for ent in msg.get("entities", []):
            meta = {kv.get("key", ""): str(kv.get("value", "")) for kv in ent.get("metadata", [])}
            cls, score, ident, vel = _entity_fields(meta, str(ent.get("id", "")))
            for cube in ent.get("cubes", []):
                pose = cube.get("pose", {})
                o = pose.get("orientation", {})
                boxes.add(i, cls, _xyz(pose.get("position", {})),
                          (float(o.get("x", 0)), float(o.get("y", 0)), float(o.get("z", 0)), float(o.get("w", 1))),
                          _xyz(cube.get("size", {})), score, ident, vel)
    return boxes.table(len(payloads), times, frames, table)


def ros2_detection3d(payloads: list[bytes], schema_data: bytes, schema_name: str, times: np.ndarray,
                     frames: np.ndarray, table: str) -> tuple[pa.Table, np.ndarray]:
    """ROS 2 vision_msgs/Detection3DArray (CDR) to box rows."""
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    decoder = DecoderFactory().decoder_for("cdr", Schema(id=1, name=schema_name, encoding="ros2msg",
                                                          data=schema_data))
    if decoder is None:
        raise ValueError(f"cannot decode {schema_name}")
    boxes = _Boxes()
    for i, data in enumerate(payloads):
        msg = decoder(data)
        for det in msg.detections:
            if not det.results:
                continue
            best = max(det.results, key=lambda r: r.hypothesis.score)
            c, o, s = det.bbox.center.position, det.bbox.center.orientation, det.bbox.size
            boxes.add(i, best.hypothesis.class_id, (c.x, c.y, c.z), (o.x, o.y, o.z, o.w), (s.x, s.y, s.z),
                      float(best.hypothesis.score), _meta_int({}, "", det.id), (np.nan, np.nan))
    return boxes.table(len(payloads), times, frames, table)


ADAPTERS: dict[str, Adapter] = {
    "foxglove-protobuf": foxglove_protobuf,
    "foxglove-json": foxglove_json,
    "ros2-detection3d": ros2_detection3d,
}
