"""EpisodeWriter: round trip of every topic through the plain mcap reader, and every write-time check."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from loopgap.errors import LogFormatError
from loopgap.logs import TOPICS, EpisodeMeta, EpisodeWriter
from loopgap.logs import contract as c


def _read_all(path: Path) -> tuple[dict[str, list[dict]], dict[str, str], dict[str, tuple[str, str]]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        by_topic: dict[str, list[dict]] = {}
        schemas: dict[str, tuple[str, str]] = {}
        for schema, channel, message in reader.iter_messages():
            decoded = orjson.loads(message.data)
            assert decoded["timestamp_ns"] == message.log_time
            by_topic.setdefault(channel.topic, []).append(decoded)
            schemas[channel.topic] = (schema.name, schema.encoding)
            assert channel.message_encoding == "json"
        meta = next(m.metadata for m in reader.iter_metadata() if m.name == c.METADATA_NAME)
    return by_topic, meta, schemas


def test_round_trip_every_topic(sample_log: Path) -> None:
    by_topic, meta, schemas = _read_all(sample_log)
    assert set(by_topic) == {t.topic for t in TOPICS}
    for spec in TOPICS:
        assert schemas[spec.topic] == (spec.schema_name, "jsonschema")
        for msg in by_topic[spec.topic]:
            assert list(msg) == [f.name for f in spec.fields]
    assert EpisodeMeta.from_metadata(meta).model == "pointpillars@80h"
    gt = by_topic["/ground_truth/objects"][3]
    assert gt["frame_idx"] == 3 and gt["timestamp_ns"] == 300_000_000
    assert gt["x_m"] == [9.25, 20.0] and gt["class"] == ["car", "pedestrian"] and gt["id"] == [1, 2]
    det = by_topic["/perception/detections"][0]
    assert det["vx_mps"] == [1.0, None] and det["score"] == [0.875, 0.5]
    assert by_topic["/planner/waypoints_gt"][0]["y_m"] == [0.5, 0.5, 0.5, 0.75]
    lidar = by_topic["/lidar/points"][2]
    assert lidar["num_points"] == 8 and lidar["point_format"] == "xyzi-f32le"
    pts = np.frombuffer(__import__("base64").b64decode(lidar["data"]), dtype="<f4").reshape(-1, 4)
    np.testing.assert_allclose(pts[:, 0], np.arange(8.0) + 2)
    outcome = by_topic["/episode/outcome"]
    assert len(outcome) == 1 and outcome[0]["driving_score"] == 60.0 and outcome[0]["collisions_vehicle"] == 1
    assert by_topic["/events"][0]["type"] == "collision_vehicle"


def test_lidar_clouds_sit_in_chunks_of_their_own(sample_log: Path) -> None:
    with open(sample_log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        lidar_ids = {cid for cid, ch in summary.channels.items() if ch.topic == "/lidar/points"}
        for chunk in summary.chunk_indexes:
            ids = set(chunk.message_index_offsets)
            assert not (ids & lidar_ids) or ids == lidar_ids, "a chunk mixes LiDAR with small topics"


def test_periodic_flush_leaves_complete_chunks(tmp_path: Path, episode_factory) -> None:  # noqa: ANN001
    path = tmp_path / "e.mcap"
    episode_factory(path, frames=30, lidar=False, flush_every_frames=5)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 5


def _writer(stream: io.BytesIO | None = None) -> EpisodeWriter:
    return EpisodeWriter(stream or io.BytesIO(), EpisodeMeta(model="m@1", route_id=0, town="T"))


BOX = [[10.0, 0.0, 0.5, 4.0, 2.0, 1.5, 0.0]]


@pytest.mark.parametrize(
    ("call", "field", "problem"),
    [
        (lambda w: w.write_ground_truth(0, ids=[1], classes=["car"], boxes=[[1.0] * 6], velocities=[[0, 0]]),
         "boxes", "expected shape (N, 7)"),
        (lambda w: w.write_ground_truth(0, ids=[1], classes=["car"], boxes=[[np.nan] + BOX[0][1:]],
                                        velocities=[[0, 0]]), "x_m", "NaN"),
        (lambda w: w.write_ground_truth(0, ids=[1], classes=["car"], boxes=[BOX[0][:4] + [0.0] + BOX[0][5:]],
                                        velocities=[[0, 0]]), "width_m", "must be > 0"),
        (lambda w: w.write_ground_truth(0, ids=[1], classes=["truck"], boxes=BOX, velocities=[[0, 0]]),
         "class", "unknown value 'truck'"),
        (lambda w: w.write_ground_truth(0, ids=[1], classes=["car"], boxes=BOX[0:1] * 1, velocities=[[np.nan, 0]]),
         "vx_mps", "NaN"),
        (lambda w: w.write_ground_truth(0, ids=[-1], classes=["car"], boxes=BOX, velocities=[[0, 0]]),
         "id", "must be >= 0"),
        (lambda w: w.write_ground_truth(0, ids=[1], classes=["car"], boxes=[BOX[0][:6] + [4.0]],
                                        velocities=[[0, 0]]), "yaw_rad", "(-pi, pi]"),
        (lambda w: w.write_detections(0, classes=["car"], boxes=BOX, scores=[1.5]), "score", "[0, 1]"),
        (lambda w: w.write_detections(0, classes=["car", "car"], boxes=BOX, scores=[0.5]), "class",
         "expected 1 classes"),
        (lambda w: w.write_ego(0, x_m=np.inf, y_m=0, yaw_rad=0, speed_mps=1), "x_m", "non-finite"),
        (lambda w: w.write_ego(0, x_m=0, y_m=0, yaw_rad=0, speed_mps=-1), "speed_mps", ">= 0"),
        (lambda w: w.write_waypoints(0, [[1.0, np.nan]]), "y_m", "non-finite"),
        (lambda w: w.write_waypoints(0, [[1.0, 0.0]], given="oracle"), "given", "expected 'perception'"),
        (lambda w: w.write_event(0, "speeding", x_m=0, y_m=0), "type", "unknown value 'speeding'"),
        (lambda w: w.write_outcome(0, status="Done", driving_score=1, route_completion=1, infraction_penalty=1,
                                   route_length_m=1, duration_s=1), "status", "unknown value 'Done'"),
        (lambda w: w.write_outcome(0, status="Completed", driving_score=101, route_completion=1,
                                   infraction_penalty=1, route_length_m=1, duration_s=1), "driving_score",
         "[0, 100]"),
        (lambda w: w.write_route(0, route_id=0, town="T", x_m=[0.0], y_m=[0.0], target_speed_mps=[1.0]), "x_m",
         "length >= 2"),
        (lambda w: w.write_lidar(0, [[0.0, 0.0, np.nan, 1.0]]), "data", "non-finite"),
    ],
)
def test_write_time_validation(call, field: str, problem: str) -> None:  # noqa: ANN001
    w = _writer()
    with pytest.raises(LogFormatError) as info:
        call(w)
    assert info.value.field == field
    assert problem in info.value.problem
    assert info.value.topic.startswith("/")


def test_frame_index_must_increase() -> None:
    w = _writer()
    w.write_ego(3, x_m=0, y_m=0, yaw_rad=0, speed_mps=0)
    with pytest.raises(LogFormatError, match=r"/ego/state frame 3 field 'frame_idx': must increase"):
        w.write_ego(3, x_m=0, y_m=0, yaw_rad=0, speed_mps=0)
    with pytest.raises(LogFormatError, match="frame_idx"):
        w.write_ego(-1, x_m=0, y_m=0, yaw_rad=0, speed_mps=0)


def test_outcome_only_once_and_closed_writer_refuses() -> None:
    w = _writer()
    kw = dict(status="Completed", driving_score=100.0, route_completion=100.0, infraction_penalty=1.0,
              route_length_m=10.0, duration_s=1.0)
    w.write_outcome(0, **kw)
    with pytest.raises(LogFormatError, match="already written"):
        w.write_outcome(1, **kw)
    w.close()
    with pytest.raises(LogFormatError, match="closed"):
        w.write_ego(5, x_m=0, y_m=0, yaw_rad=0, speed_mps=0)


def test_integer_class_codes_and_empty_frames(tmp_path: Path) -> None:
    path = tmp_path / "e.mcap"
    with EpisodeWriter(path, EpisodeMeta(model="m@1", route_id=0, town="T")) as w:
        w.write_ground_truth(0, ids=[7], classes=np.array([1]), boxes=BOX, velocities=[[0.0, 0.0]])
        w.write_detections(0, classes=np.zeros(0, dtype=int), boxes=np.zeros((0, 7)), scores=np.zeros(0))
    by_topic, _, _ = _read_all(path)
    assert by_topic["/ground_truth/objects"][0]["class"] == ["pedestrian"]
    assert by_topic["/perception/detections"][0]["x_m"] == []


def test_exception_inside_context_still_leaves_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "e.mcap"
    def crash() -> None:
        with EpisodeWriter(path, EpisodeMeta(model="m@1", route_id=0, town="T")) as w:
            w.write_ego(0, x_m=0, y_m=0, yaw_rad=0, speed_mps=0)
            raise RuntimeError("simulator crashed")

    with pytest.raises(RuntimeError, match="simulator crashed"):
        crash()
    by_topic, _, _ = _read_all(path)
    assert len(by_topic["/ego/state"]) == 1


@pytest.mark.parametrize("hz", [float("inf"), float("nan"), 0.0, -10.0])
def test_frame_rate_must_be_finite_and_positive_11(hz: float) -> None:
    # Regression (issue 11, defect 6 of the follow-ups): `if not meta.hz > 0` let inf through, and the log it
    # wrote (every frame at log time 0) was then refused by the reader's EpisodeMeta.from_metadata.
    meta = EpisodeMeta(model="m@1", route_id=0, town="T", hz=hz)
    with pytest.raises(LogFormatError) as info:
        EpisodeWriter(io.BytesIO(), meta)
    assert info.value.field == "hz" and "finite number > 0" in info.value.problem
    with pytest.raises(ValueError, match="finite number > 0"):
        c.EpisodeMeta.from_metadata(meta.to_metadata())
