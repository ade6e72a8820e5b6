"""Issue 11, defect 10: values the contract forbids were ingested as ``ok``; each is now quarantined.

Each log is written with mcap's plain ``Writer`` (the EpisodeWriter refuses them) and differs from a valid
log in one value. Ingest must quarantine it with one line naming the file and the field, and
``loopgap validate`` must call it invalid.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson
import pytest
from mcap.writer import Writer

from loopgap.ingest import ingest_paths
from loopgap.logs import contract as c
from loopgap.logs.validate import validate_file
from loopgap.store import open_store

FRAMES = 3
Messages = dict[str, list[dict[str, Any]]]


def _ego(k: int) -> dict[str, Any]:
    return {"frame_idx": k, "timestamp_ns": k * 100, "x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 1.0,
            "steer": 0.0, "throttle": 0.0, "brake": 0.0}


def _boxes(k: int, *, det: bool) -> dict[str, Any]:
    m: dict[str, Any] = {"frame_idx": k, "timestamp_ns": k * 100, "class": ["car", "car"]}
    for name in ("x_m", "y_m", "z_m", "yaw_rad", "vx_mps", "vy_mps"):
        m[name] = [0.5, 1.5]
    for name in ("length_m", "width_m", "height_m"):
        m[name] = [1.0, 2.0]
    if det:
        m["score"] = [0.5, 0.7]
    else:
        m["id"] = [0, 1]
    return m


def _outcome() -> dict[str, Any]:
    counts = dict.fromkeys(("collisions_vehicle", "collisions_pedestrian", "collisions_static", "red_light",
                            "stop_sign", "route_deviation", "blocked", "timeout"), 0)
    return {"frame_idx": FRAMES - 1, "timestamp_ns": (FRAMES - 1) * 100, "status": "Completed",
            "driving_score": 100.0, "route_completion": 100.0, "infraction_penalty": 1.0, **counts,
            "route_length_m": 10.0, "duration_s": 0.2}


def _messages(frames: int = FRAMES) -> Messages:
    return {
        c.EGO_STATE.topic: [_ego(k) for k in range(frames)],
        c.ROUTE.topic: [{"frame_idx": 0, "timestamp_ns": 0, "route_id": 1, "town": "T", "length_m": 10.0,
                         "x_m": [0.0, 10.0], "y_m": [0.0, 0.0], "target_speed_mps": [5.0, 5.0]}],
        c.GROUND_TRUTH.topic: [_boxes(k, det=False) for k in range(frames)],
        c.DETECTIONS.topic: [_boxes(k, det=True) for k in range(frames)],
        c.OUTCOME.topic: [_outcome()],
    }


def _write(path: Path, messages: Messages, meta: dict[str, str], log_time: Callable[[str, dict], int]) -> None:
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        w.add_metadata(c.METADATA_NAME, meta)
        for topic, msgs in messages.items():
            spec = c.TOPICS_BY_NAME[topic]
            sid = w.register_schema(spec.schema_name, "jsonschema", orjson.dumps(c.json_schema(spec)))
            cid = w.register_channel(topic, "json", sid)
            for m in msgs:
                t = log_time(topic, m)
                w.add_message(cid, t, orjson.dumps(m), t)
        w.finish()


def _set(topic: str, index: int, name: str, value: Any) -> Callable[[Messages], None]:
    def change(messages: Messages) -> None:
        messages[topic][index][name] = value
    return change


def _no_frames(messages: Messages) -> None:
    for topic in (c.EGO_STATE.topic, c.GROUND_TRUTH.topic, c.DETECTIONS.topic):
        messages[topic].clear()


# name: (change to the messages, metadata overrides, log-time shift, expected text after "<path>: ")
CASES: dict[str, tuple[Callable[[Messages], None] | None, dict[str, str], int, str]] = {
    **{f"hz_{v}": (None, {"hz": v}, 0, f"metadata record 'loopgap.episode': bad or missing key 'hz' = '{v}' "
                   "(must be a finite number > 0)") for v in ("nan", "inf", "0", "-10")},
    **{f"negative_{k}": (None, {k: "-1"}, 0, f"metadata record 'loopgap.episode': bad or missing key '{k}' = '-1' "
                         + ("(must be a string or an integer >= 0, got -1)" if k == "route_id" else
                            f"(must be an integer >= {1 if k == 'contract_version' else 0})"))
       for k in ("route_id", "repetition", "contract_version")},
    "fractional_frame": (_set(c.EGO_STATE.topic, 2, "frame_idx", 2.5), {}, 0,
                         "message does not match its schema: /ego/state field 'frame_idx': expected integers"),
    "fractional_box_id": (_set(c.GROUND_TRUTH.topic, 1, "id", [0, 1.5]), {}, 0,
                          "message does not match its schema: /ground_truth/objects frame 1 field 'id': "
                          "expected integers at index 1"),
    "true_in_float_list": (_set(c.DETECTIONS.topic, 1, "x_m", [True, 0.5]), {}, 0,
                           "message does not match its schema: /perception/detections frame 1 field 'x_m': "
                           "expected float values at index 0"),
    "true_in_nullable_list": (_set(c.DETECTIONS.topic, 1, "vx_mps", [None, True]), {}, 0,
                              "message does not match its schema: /perception/detections frame 1 field 'vx_mps': "
                              "expected float values at index 1"),
    "true_as_float_scalar": (_set(c.EGO_STATE.topic, 1, "speed_mps", True), {}, 0,
                             "message does not match its schema: /ego/state frame 1 field 'speed_mps': "
                             "expected float values"),
    "timestamp_not_log_time": (None, {}, 7, "message does not match its schema: /ego/state frame 0 field "
                               "'timestamp_ns': 0 differs from the MCAP log_time 7"),
    "no_frames": (_no_frames, {}, 0, "the episode has no frames (no message on /ego/state)"),
    # Issue 12: the writer alone held steer to [-1, 1]; the contract's one table of checks now does.
    "steer_out_of_range": (_set(c.EGO_STATE.topic, 1, "steer", 1.5), {}, 0,
                           "message does not match its schema: /ego/state frame 1 field 'steer': must be in [-1, 1]"),
}


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("gaps") / "logs"
    d.mkdir()
    for route, (name, (change, meta, shift, _)) in enumerate([("good", (None, {}, 0, "")), *CASES.items()]):
        messages = _messages()
        if change is not None:
            change(messages)
        md = {**c.EpisodeMeta(model="m@1", route_id=route, town="T").to_metadata(), **meta}
        _write(d / f"{name}.mcap", messages, md, lambda _t, m, s=shift: m["timestamp_ns"] + s)
    return d


@pytest.fixture(scope="module")
def ingested(logs: Path) -> tuple[Path, dict[str, Any]]:
    root = logs.parent / "store"
    report = ingest_paths([logs], root)
    return root, {"": report} | {Path(f.path).stem: f for f in report.files}


def test_the_valid_log_is_ok_11(ingested: tuple[Path, dict[str, Any]]) -> None:
    root, by_name = ingested
    assert (by_name["good"].action, by_name["good"].status) == ("ingested", "ok")
    assert by_name[""].exit_code == 3
    stored = open_store(root).sql("select frame_idx from frames order by frame_idx").to_pylist()
    assert [r["frame_idx"] for r in stored] == list(range(FRAMES)), "nothing of a quarantined log is visible"


@pytest.mark.parametrize("name", list(CASES))
def test_contract_violation_is_quarantined_naming_the_field_11(logs: Path, ingested: tuple[Path, dict[str, Any]],
                                                               name: str) -> None:
    f = ingested[1][name]
    assert (f.action, f.error) == ("quarantined", f"{logs / name}.mcap: {CASES[name][3]}")


@pytest.mark.parametrize("name", list(CASES))
def test_validate_calls_it_invalid_11(logs: Path, name: str) -> None:
    assert validate_file(logs / "good.mcap").ok
    assert not validate_file(logs / f"{name}.mcap").ok
