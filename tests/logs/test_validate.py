"""``validate_file`` / ``loopgap validate``: a good file, a truncated file, and one file per kind of defect.

Defective files are written with the plain mcap writer (the EpisodeWriter refuses to write them), so each
test states exactly what is broken.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import orjson
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.writer import Writer

from loopgap.cli import cli
from loopgap.logs import contract as c
from loopgap.logs.validate import check_message, check_messages, validate_file, validate_files


def _box_msg(frame: int, **over: Any) -> dict[str, Any]:
    msg: dict[str, Any] = {"frame_idx": frame, "timestamp_ns": frame * 100_000_000, "id": [1], "class": ["car"],
                           "x_m": [5.0], "y_m": [0.0], "z_m": [0.5], "length_m": [4.0], "width_m": [2.0],
                           "height_m": [1.5], "yaw_rad": [0.0], "vx_mps": [0.0], "vy_mps": [0.0]}
    msg.update(over)
    return msg


def _ego(frame: int) -> dict[str, Any]:
    return {"frame_idx": frame, "timestamp_ns": frame * 100_000_000, "x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0,
            "speed_mps": 1.0, "steer": 0.0, "throttle": 0.0, "brake": 0.0}


def _det(frame: int) -> dict[str, Any]:
    msg = _box_msg(frame)
    del msg["id"]
    msg["score"] = [0.5]
    return msg


ROUTE = {"frame_idx": 0, "timestamp_ns": 0, "route_id": 0, "town": "T", "length_m": 10.0, "x_m": [0.0, 10.0],
         "y_m": [0.0, 0.0], "target_speed_mps": [5.0, 5.0]}
OUTCOME = {"frame_idx": 2, "timestamp_ns": 200_000_000, "status": "Completed", "driving_score": 100.0,
           "route_completion": 100.0, "infraction_penalty": 1.0, "collisions_vehicle": 0,
           "collisions_pedestrian": 0, "collisions_static": 0, "red_light": 0, "stop_sign": 0,
           "route_deviation": 0, "blocked": 0, "timeout": 0, "route_length_m": 10.0, "duration_s": 0.2}


def _good_messages() -> list[tuple[str, dict[str, Any]]]:
    msgs: list[tuple[str, dict[str, Any]]] = [("/route", ROUTE)]
    for k in range(3):
        msgs += [("/ego/state", _ego(k)), ("/ground_truth/objects", _box_msg(k)), ("/perception/detections", _det(k))]
    msgs.append(("/episode/outcome", OUTCOME))
    return msgs


def write_raw(path: Path, messages: list[tuple[str, dict[str, Any]]], *, versions: dict[str, int] | None = None,
              metadata: dict[str, str] | None = None, metadata_name: str = c.METADATA_NAME,
              schema_names: dict[str, str] | None = None) -> Path:
    """Write messages as-is with the plain mcap writer."""
    versions = versions or {}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(metadata_name, metadata if metadata is not None else
                       c.EpisodeMeta(model="m@1", route_id=0, town="T").to_metadata())
        channels: dict[str, int] = {}
        for topic, msg in messages:
            if topic not in channels:
                spec = c.TOPICS_BY_NAME[topic]
                schema = c.json_schema(spec)
                schema["version"] = versions.get(topic, spec.version)
                name = (schema_names or {}).get(topic, spec.schema_name)
                sid = w.register_schema(name, "jsonschema", orjson.dumps(schema))
                channels[topic] = w.register_channel(topic, "json", sid)
            log_time = msg.pop("_log_time", msg["timestamp_ns"])
            w.add_message(channels[topic], log_time, orjson.dumps(msg), log_time)
        w.finish()
    return path


def test_good_file(sample_log: Path) -> None:
    report = validate_file(sample_log)
    assert report.ok, report.errors
    assert report.frames == 12 and report.model == "pointpillars@80h" and not report.warnings


def test_raw_good_file_passes_with_warnings_for_optional_topics(tmp_path: Path) -> None:
    report = validate_file(write_raw(tmp_path / "g.mcap", _good_messages()))
    assert report.ok, report.errors
    assert any("/planner/waypoints" in w for w in report.warnings)


def test_truncated_file(tmp_path: Path, episode_factory) -> None:  # noqa: ANN001
    path = tmp_path / "t.mcap"
    episode_factory(path, frames=60, flush_every_frames=10)
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    # Cut through the middle of the last chunk, as a recorder killed while writing it would leave the file.
    last = max(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
    path.write_bytes(data[: last.chunk_start_offset + last.chunk_length // 2])
    report = validate_file(path)
    assert not report.ok and report.truncated
    assert any(e.startswith("truncated file") for e in report.errors)
    assert any("missing outcome" in e for e in report.errors)
    assert report.frames > 10, "complete chunks before the cut must be salvaged"


def _defect(tmp_path: Path, name: str) -> Path:
    msgs = _good_messages()
    path = tmp_path / f"{name}.mcap"
    if name == "missing_topic":
        return write_raw(path, [m for m in msgs if m[0] != "/perception/detections"])
    if name == "schema_version":
        return write_raw(path, msgs, versions={"/ground_truth/objects": 99})
    if name == "schema_name":
        return write_raw(path, msgs, schema_names={"/ego/state": "other.Pose"})
    if name == "non_monotonic":
        ego = [m for m in msgs if m[0] == "/ego/state"]
        rest = [m for m in msgs if m[0] != "/ego/state"]
        return write_raw(path, rest + [ego[0], ego[2], ("/ego/state", {**_ego(1), "timestamp_ns": 300_000_000})])
    if name == "nan":
        # JSON cannot carry NaN; recorders that write it get the non-standard token, which is invalid JSON,
        # so a NaN arrives as null in a non-nullable field.
        return write_raw(path, msgs[:2] + [("/ground_truth/objects", _box_msg(0, x_m=[None]))] + msgs[3:])
    if name == "impossible_box":
        return write_raw(path, msgs[:2] + [("/ground_truth/objects", _box_msg(0, length_m=[-4.0]))] + msgs[3:])
    if name == "ragged_columns":
        return write_raw(path, msgs[:2] + [("/ground_truth/objects", _box_msg(0, y_m=[0.0, 1.0]))] + msgs[3:])
    if name == "unknown_class":
        return write_raw(path, msgs[:2] + [("/ground_truth/objects", _box_msg(0, **{"class": ["ufo"]}))] + msgs[3:])
    if name == "missing_outcome":
        return write_raw(path, [m for m in msgs if m[0] != "/episode/outcome"])
    if name == "no_metadata":
        return write_raw(path, msgs, metadata={"model": "m@1"}, metadata_name="other.meta")
    if name == "timestamp_mismatch":
        bad = {**_ego(1), "_log_time": 123}
        return write_raw(path, [m if m[1] is not msgs[4][1] else ("/ego/state", bad) for m in msgs])
    raise AssertionError(name)


DEFECTS = {
    "missing_topic": "missing required topic /perception/detections",
    "schema_version": "unknown schema version 99",
    "schema_name": "expected 'loopgap.EgoState', got 'other.Pose'",
    "non_monotonic": "non-monotonic frame index",
    "nan": "field 'x_m': null is not allowed",
    "impossible_box": "field 'length_m': must be > 0",
    "ragged_columns": "field 'y_m': has 2 values but 'id' has 1",
    "unknown_class": "unknown value 'ufo'",
    "missing_outcome": "missing outcome",
    "no_metadata": "missing metadata record 'loopgap.episode'",
    "timestamp_mismatch": "differs from the MCAP log_time",
}


@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_each_defect_is_reported(tmp_path: Path, defect: str) -> None:
    report = validate_file(_defect(tmp_path, defect))
    assert not report.ok
    assert any(DEFECTS[defect] in e for e in report.errors), report.errors


def test_not_mcap_and_empty(tmp_path: Path) -> None:
    (tmp_path / "a.mcap").write_bytes(b"hello world, not mcap")
    (tmp_path / "b.mcap").write_bytes(b"")
    reports = validate_files([tmp_path])
    assert [r.errors for r in reports] == [["not an MCAP file (bad magic bytes)"], ["empty file"]]


def test_repeated_problems_are_collapsed(tmp_path: Path) -> None:
    msgs = [("/route", ROUTE)]
    for k in range(10):
        msgs += [("/ego/state", _ego(k)), ("/ground_truth/objects", _box_msg(k, width_m=[0.0])),
                 ("/perception/detections", _det(k))]
    report = validate_file(write_raw(tmp_path / "r.mcap", msgs + [("/episode/outcome", OUTCOME)]))
    width = [e for e in report.errors if "width_m" in e]
    assert len(width) == 4 and "7 more like this" in width[-1]


def test_check_message_catches_type_errors() -> None:
    spec = c.GROUND_TRUTH
    problems = check_message(spec, _box_msg(0, id=[1.5], frame_idx=0, extra=1))
    text = [str(p) for p in problems]
    assert "/ground_truth/objects frame 0 field 'extra': unknown field" in text
    assert "/ground_truth/objects frame 0 field 'id': expected integers at index 0" in text
    assert [str(p) for p in check_message(spec, {"frame_idx": 0})][0].endswith("field 'timestamp_ns': missing")


# --- the CLI ---------------------------------------------------------------------------------------------------


def test_cli_good_bad_and_json(tmp_path: Path, sample_log: Path) -> None:
    runner = CliRunner()
    ok = runner.invoke(cli, ["validate", str(sample_log)])
    assert ok.exit_code == 0, ok.output
    assert "1 of 1 files valid" in ok.output
    bad = _defect(tmp_path, "impossible_box")
    res = runner.invoke(cli, ["validate", str(sample_log), str(bad)])
    assert res.exit_code == 1
    assert "length_m" in res.output and "1 of 2 files valid" in res.output
    js = runner.invoke(cli, ["validate", "--json", str(bad)])
    doc = json.loads(js.output)
    assert js.exit_code == 1 and doc[0]["ok"] is False and doc[0]["path"] == str(bad)


def test_cli_missing_path_is_one_line_error(tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["validate", str(tmp_path / "nope.mcap")])
    assert res.exit_code == 1
    assert res.output.strip().count("\n") == 0 and "no such file or directory" in res.output


def test_batched_checks_name_each_offending_frame() -> None:
    msgs = [_box_msg(0), _box_msg(1, width_m=[-1.0]), _box_msg(2, x_m=[None]), _box_msg(3, length_m=[0.0])]
    text = [str(p) for p in check_messages(c.GROUND_TRUTH, msgs)]
    assert text == [
        "/ground_truth/objects frame 1 field 'width_m': must be > 0 at index 0",
        "/ground_truth/objects frame 2 field 'x_m': null is not allowed at index 0",
        "/ground_truth/objects frame 3 field 'length_m': must be > 0 at index 0",
    ]
