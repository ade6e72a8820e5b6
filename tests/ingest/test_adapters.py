"""Adapters for foreign logs, each tested on a fixture written by that library's own writer."""

from __future__ import annotations

import math
from pathlib import Path

import orjson
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.writer import Writer
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from loopgap.ingest import ingest_paths
from loopgap.store import open_store

# Two boxes per frame: a car at yaw 0.5 rad with score 0.9, a walker (-> pedestrian) with score 0.4, and a
# traffic sign that maps to no class and is dropped.
_YAW = 0.5
_Q = (0.0, 0.0, math.sin(_YAW / 2), math.cos(_YAW / 2))
_ENTITIES = [("car", 0.9, (10.0, 2.0, 0.8), (4.5, 1.9, 1.6)), ("walker", 0.4, (5.0, -1.0, 0.9), (0.6, 0.6, 1.8)),
             ("traffic_sign", 0.8, (7.0, 3.0, 2.0), (0.2, 0.6, 0.6))]


def _scene_dict(k: int) -> dict:
    return {"deletions": [], "entities": [
        {"timestamp": {"sec": 0, "nsec": k}, "frame_id": "ego", "id": f"ent{i}", "frame_locked": True,
         "metadata": [{"key": "class", "value": cls}, {"key": "score", "value": str(score)},
                      {"key": "id", "value": str(i)}],
         "cubes": [{"pose": {"position": dict(zip("xyz", pos, strict=True)),
                             "orientation": dict(zip("xyzw", _Q, strict=True))},
                    "size": dict(zip("xyz", size, strict=True)), "color": {"r": 1, "g": 0, "b": 0, "a": 1}}]}
        for i, (cls, score, pos, size) in enumerate(_ENTITIES)]}


def _check(root: Path, frames: int) -> None:
    rows = open_store(root).sql("select frame_idx, class, x_m, length_m, yaw_rad, score from detections "
                                "order by frame_idx, class").to_pylist()
    assert len(rows) == 2 * frames
    car, ped = rows[0], rows[1]
    assert (car["class"], ped["class"]) == ("car", "pedestrian")
    assert car["x_m"] == 10.0 and car["length_m"] == 4.5
    assert math.isclose(car["yaw_rad"], _YAW, abs_tol=1e-12)
    assert (car["score"], ped["score"]) == (0.9, 0.4)
    assert [r["frame_idx"] for r in rows[::2]] == list(range(frames))
    eps = open_store(root).sql("select model, route_id, source, n_frames from episodes").to_pylist()
    assert eps == [{"model": "detA", "route_id": "RouteScenario_4", "source": "foreign", "n_frames": frames}]


def test_foxglove_protobuf(tmp_path: Path) -> None:
    log = tmp_path / "detA" / "route_4.mcap"
    log.parent.mkdir()
    with log.open("wb") as fh:
        w = ProtobufWriter(fh)
        for k in range(3):
            msg = SceneUpdate()
            msg.ParseFromString(_proto_bytes(k))
            w.write_message("/scene", msg, log_time=k * 100_000_000, publish_time=k * 100_000_000)
        w.finish()
    report = ingest_paths([tmp_path], tmp_path / "s", adapter_topics={"detections": "/scene"})
    assert [f.action for f in report.files] == ["ingested"], report.files
    assert "foxglove-protobuf adapter" in report.files[0].notes[0]
    _check(tmp_path / "s", 3)


def _proto_bytes(k: int) -> bytes:
    from google.protobuf import json_format

    msg = SceneUpdate()
    d = _scene_dict(k)
    for ent in d["entities"]:
        ent["timestamp"] = f"1970-01-01T00:00:00.{k:09d}Z"  # protobuf JSON spells Timestamp as RFC 3339
    json_format.ParseDict(d, msg)
    return msg.SerializeToString()


def test_foxglove_json(tmp_path: Path) -> None:
    log = tmp_path / "detA" / "route_4.mcap"
    log.parent.mkdir()
    with log.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.SceneUpdate", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/scene", "json", sid)
        for k in range(4):
            w.add_message(cid, k * 100, orjson.dumps(_scene_dict(k)), k * 100)
        w.finish()
    report = ingest_paths([tmp_path], tmp_path / "s", adapter_topics={"detections": "/scene"})
    assert [f.action for f in report.files] == ["ingested"], report.files
    _check(tmp_path / "s", 4)


_ROS2_MSGDEF = """std_msgs/Header header
vision_msgs/Detection3D[] detections
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: vision_msgs/Detection3D
std_msgs/Header header
vision_msgs/ObjectHypothesisWithPose[] results
vision_msgs/BoundingBox3D bbox
string id
================================================================================
MSG: vision_msgs/ObjectHypothesisWithPose
vision_msgs/ObjectHypothesis hypothesis
geometry_msgs/PoseWithCovariance pose
================================================================================
MSG: vision_msgs/ObjectHypothesis
string class_id
float64 score
================================================================================
MSG: geometry_msgs/PoseWithCovariance
geometry_msgs/Pose pose
float64[36] covariance
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
================================================================================
MSG: vision_msgs/BoundingBox3D
geometry_msgs/Pose center
geometry_msgs/Vector3 size
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def test_ros2_detection3d_array(tmp_path: Path) -> None:
    log = tmp_path / "detA" / "route_4.mcap"
    log.parent.mkdir()
    header = {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "ego"}
    zero_pose = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    with log.open("wb") as fh:
        w = Ros2Writer(fh)
        schema = w.register_msgdef("vision_msgs/msg/Detection3DArray", _ROS2_MSGDEF)
        for k in range(2):
            dets = []
            for i, (cls, score, pos, size) in enumerate(_ENTITIES):
                dets.append({
                    "header": header, "id": str(i),
                    # A weaker second hypothesis: the adapter takes the best one.
                    "results": [{"hypothesis": {"class_id": "vehicle", "score": 0.1}, "pose": {
                        "pose": zero_pose, "covariance": [0.0] * 36}},
                        {"hypothesis": {"class_id": cls, "score": score},
                         "pose": {"pose": zero_pose, "covariance": [0.0] * 36}}],
                    "bbox": {"center": {"position": dict(zip("xyz", pos, strict=True)),
                                        "orientation": dict(zip("xyzw", _Q, strict=True))},
                             "size": dict(zip("xyz", size, strict=True))}})
            w.write_message("/detections", schema, {"header": header, "detections": dets},
                            log_time=k * 100, publish_time=k * 100)
        w.finish()
    report = ingest_paths([tmp_path], tmp_path / "s", adapter_topics={"detections": "/detections"})
    assert [f.action for f in report.files] == ["ingested"], report.files
    rows = open_store(tmp_path / "s").sql("select class, score from detections order by frame_idx, class").to_pylist()
    # traffic_sign's best hypothesis (0.8) maps to no class -> dropped, so 2 boxes per frame remain.
    assert rows == [{"class": "car", "score": 0.9}, {"class": "pedestrian", "score": 0.4}] * 2
    _check(tmp_path / "s", 2)


def test_foreign_log_without_adapter_is_quarantined(tmp_path: Path) -> None:
    log = tmp_path / "x.mcap"
    with log.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.SceneUpdate", "jsonschema", b"{}")
        cid = w.register_channel("/scene", "json", sid)
        w.add_message(cid, 0, orjson.dumps(_scene_dict(0)), 0)
        w.finish()
    (f,) = ingest_paths([log], tmp_path / "s").files
    assert f.action == "quarantined" and "adapter_topics" in f.error


def test_foxglove_json_ground_truth_needs_velocities(tmp_path: Path) -> None:
    def write(path: Path, with_velocity: bool) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as fh:
            w = Writer(fh)
            w.start()
            sid = w.register_schema("foxglove.SceneUpdate", "jsonschema", b"{}")
            cid = w.register_channel("/gt", "json", sid)
            for k in range(2):
                scene = _scene_dict(k)
                if with_velocity:
                    for ent in scene["entities"]:
                        ent["metadata"] += [{"key": "vx_mps", "value": "1.5"}, {"key": "vy_mps", "value": "-0.5"}]
                w.add_message(cid, k * 100, orjson.dumps(scene), k * 100)
            w.finish()

    write(tmp_path / "detA" / "route_4.mcap", True)
    write(tmp_path / "detB" / "route_5.mcap", False)
    report = ingest_paths([tmp_path], tmp_path / "s", adapter_topics={"ground_truth": "/gt"})
    ok, bad = report.files
    assert ok.action == "ingested"
    rows = open_store(tmp_path / "s").sql("select id, class, vx_mps, vy_mps from ground_truth "
                                          "order by frame_idx, id").to_pylist()
    assert rows[:2] == [{"id": 0, "class": "car", "vx_mps": 1.5, "vy_mps": -0.5},
                        {"id": 1, "class": "pedestrian", "vx_mps": 1.5, "vy_mps": -0.5}]
    assert bad.action == "quarantined"
    assert bad.error.startswith(str(tmp_path / "detB" / "route_5.mcap")) and "vx_mps" in bad.error
