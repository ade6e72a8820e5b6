"""Bad input: one clear line per file naming it and what is wrong; the batch goes on; exit code 3."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import orjson
import pytest
from click.testing import CliRunner
from mcap.writer import Writer

from loopgap.cli import cli
from loopgap.cli import ingest as ingest_cmd
from loopgap.ingest import ingest_paths
from loopgap.logs import contract as c
from loopgap.store import open_store

if "ingest" not in cli.commands:
    cli.add_command(ingest_cmd.command)


def _raw_log(path: Path, messages: dict[str, list[dict[str, Any]]], *, versions: dict[str, int] | None = None,
             meta: bool = True) -> None:
    """A log written with mcap's plain Writer, so it can break the contract in ways EpisodeWriter refuses."""
    versions = versions or {}
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        if meta:
            w.add_metadata(c.METADATA_NAME, c.EpisodeMeta(model="m@1", route_id=1, town="T").to_metadata())
        for topic, msgs in messages.items():
            spec = c.TOPICS_BY_NAME[topic]
            schema = {**c.json_schema(spec), "version": versions.get(topic, spec.version)}
            sid = w.register_schema(spec.schema_name, "jsonschema", orjson.dumps(schema))
            cid = w.register_channel(topic, "json", sid)
            for m in msgs:
                w.add_message(cid, m["timestamp_ns"], orjson.dumps(m), m["timestamp_ns"])
        w.finish()


def _ego(k: int) -> dict[str, Any]:
    return {"frame_idx": k, "timestamp_ns": k * 100, "x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 1.0,
            "steer": 0.0, "throttle": 0.0, "brake": 0.0}


def _boxes(k: int, n: int, *, det: bool) -> dict[str, Any]:
    m: dict[str, Any] = {"frame_idx": k, "timestamp_ns": k * 100, "class": ["car"] * n}
    for name in ("x_m", "y_m", "z_m", "yaw_rad", "vx_mps", "vy_mps"):
        m[name] = [0.5] * n
    for name in ("length_m", "width_m", "height_m"):
        m[name] = [1.0] * n
    if det:
        m["score"] = [0.5] * n
    else:
        m["id"] = list(range(n))
    return m


def _route() -> dict[str, Any]:
    return {"frame_idx": 0, "timestamp_ns": 0, "route_id": 1, "town": "T", "length_m": 10.0, "x_m": [0.0, 10.0],
            "y_m": [0.0, 0.0], "target_speed_mps": [5.0, 5.0]}


def _valid_messages(frames: int = 3) -> dict[str, list[dict[str, Any]]]:
    return {
        c.EGO_STATE.topic: [_ego(k) for k in range(frames)],
        c.ROUTE.topic: [_route()],
        c.GROUND_TRUTH.topic: [_boxes(k, 2, det=False) for k in range(frames)],
        c.DETECTIONS.topic: [_boxes(k, 2, det=True) for k in range(frames)],
    }


@pytest.fixture
def bad_dir(tmp_path: Path, make_episode: Any) -> Path:
    d = tmp_path / "in"
    d.mkdir()
    make_episode(d / "good.mcap")
    (d / "notmcap.mcap").write_bytes(b"hello, I am a text file\n")
    (d / "empty.mcap").write_bytes(b"")
    # A corrupt chunk: flip bytes inside the first chunk's compressed records.
    make_episode(d / "corrupt.mcap", route_id=7)
    data = bytearray((d / "corrupt.mcap").read_bytes())
    for i in range(400, 440):
        data[i] ^= 0xFF
    (d / "corrupt.mcap").write_bytes(bytes(data))
    _raw_log(d / "version.mcap", _valid_messages(), versions={c.DETECTIONS.topic: 9})
    msgs = _valid_messages()
    del msgs[c.DETECTIONS.topic]
    del msgs[c.ROUTE.topic]
    _raw_log(d / "missing.mcap", msgs)
    msgs = _valid_messages()
    msgs[c.DETECTIONS.topic][2]["x_m"] = ["far", 1.0]
    _raw_log(d / "badmsg.mcap", msgs)
    msgs = _valid_messages()
    msgs[c.DETECTIONS.topic][1]["width_m"] = [1.0, -2.0]
    _raw_log(d / "negative.mcap", msgs)
    msgs = _valid_messages()
    msgs[c.GROUND_TRUTH.topic][1]["y_m"] = [1.0]
    _raw_log(d / "lengths.mcap", msgs)
    _raw_log(d / "nometa.mcap", _valid_messages(), meta=False)
    # A CRC mismatch: uncompressed chunks, one digit of a box changed (still valid JSON, so only the CRC sees it).
    make_episode(d / "crc.mcap", route_id=8, compression="none")
    data = (d / "crc.mcap").read_bytes()
    at = data.index(b'"x_m":[') + len(b'"x_m":[') + 1
    digit = data[at:at + 1]
    (d / "crc.mcap").write_bytes(data[:at] + (b"1" if digit != b"1" else b"2") + data[at + 1:])
    return d


EXPECTED = {
    "notmcap.mcap": "not an MCAP file",
    "empty.mcap": "empty file",
    "corrupt.mcap": "corrupt chunk",
    "version.mcap": "topic /perception/detections: unknown schema version 9 of loopgap.Detections",
    "missing.mcap": "required topics missing: /route, /perception/detections",
    "badmsg.mcap": "/perception/detections frame 2 field 'x_m'",
    "negative.mcap": "/perception/detections frame 1 field 'width_m': must be > 0",
    "lengths.mcap": "/ground_truth/objects frame 1 field 'y_m': has 1 values but id has 2",
    "nometa.mcap": "no 'loopgap.episode' metadata record",
    "crc.mcap": "CRC mismatch",
}


def test_each_bad_file_is_quarantined_with_its_reason(tmp_path: Path, bad_dir: Path) -> None:
    root = tmp_path / "store"
    report = ingest_paths([bad_dir], root)
    by_name = {Path(f.path).name: f for f in report.files}
    assert by_name["good.mcap"].action == "ingested"
    for name, text in EXPECTED.items():
        f = by_name[name]
        assert f.action == "quarantined", name
        assert text in f.error, (name, f.error)
        assert f.error.startswith(str(bad_dir / name)), "the line names the file"
        assert "\n" not in f.error
    assert report.exit_code == 3
    # Nothing of a quarantined file is visible; the manifest records why.
    store = open_store(root)
    assert store.sql("select count(*) as n from episodes").to_pylist() == [{"n": 1}]
    reasons = {r["path"]: r["error"] for r in store.sql(
        "select path, error from manifest where status = 'quarantined'").to_pylist()}
    assert len(reasons) == len(EXPECTED)
    # Quarantined files are retried on the next run (they may have been fixed) and fail the same way.
    again = ingest_paths([bad_dir], root)
    assert again.count("skipped") == 1 and again.quarantined == len(EXPECTED)


def test_cli_prints_one_line_per_bad_file_and_exits_3(tmp_path: Path, bad_dir: Path) -> None:
    res = CliRunner().invoke(cli, ["ingest", str(bad_dir), "--store", str(tmp_path / "s"), "--jobs", "1"])
    assert res.exit_code == 3, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("quarantined ")]
    assert len(lines) == len(EXPECTED)
    assert "quarantined" in res.output and "ingested" in res.output and "MB/s" in res.output


def test_empty_directory(tmp_path: Path) -> None:
    (tmp_path / "nothing").mkdir()
    res = CliRunner().invoke(cli, ["ingest", str(tmp_path / "nothing"), "--store", str(tmp_path / "s")])
    assert res.exit_code == 1
    assert "no *.mcap or *.json files" in res.output
    report = ingest_paths([tmp_path / "nothing"], tmp_path / "s")
    assert report.empty == (str(tmp_path / "nothing"),)


def test_missing_path_is_reported_and_the_batch_goes_on(tmp_path: Path, make_episode: Any) -> None:
    make_episode(tmp_path / "ok.mcap")
    report = ingest_paths([tmp_path / "nope", tmp_path / "ok.mcap"], tmp_path / "s")
    assert [f.action for f in report.files] == ["quarantined", "ingested"]
    assert "no such file" in report.files[0].error


# --- issue 11, defect 10: what the walk cannot read is reported, not skipped or misnamed -----------------------


def test_unreadable_subdirectory_is_reported_and_exits_3_11(tmp_path: Path, make_episode: Any,
                                                            deny_listing: Any) -> None:
    d = tmp_path / "in"
    (d / "locked").mkdir(parents=True)
    make_episode(d / "good.mcap")
    make_episode(d / "locked" / "hidden.mcap", route_id=4)
    deny_listing(d / "locked")
    line = f"{d / 'locked'}: cannot read directory (Permission denied); its files were not ingested"
    report = ingest_paths([d], tmp_path / "s")
    assert [f.action for f in report.files] == ["ingested"]
    assert report.unreadable == (line,)
    assert report.exit_code == 3
    res = CliRunner().invoke(cli, ["ingest", str(d), "--store", str(tmp_path / "s2")])
    assert res.exit_code == 3, res.output
    assert f"unreadable {line}" in res.output.splitlines()


def test_directory_with_only_an_unreadable_subdirectory_is_not_called_empty_11(
        tmp_path: Path, deny_listing: Any) -> None:
    d = tmp_path / "in"
    (d / "locked").mkdir(parents=True)
    deny_listing(d / "locked")
    res = CliRunner().invoke(cli, ["ingest", str(d), "--store", str(tmp_path / "s")])
    assert res.exit_code == 1, res.output
    assert "cannot read directory (Permission denied)" in res.output
    assert "empty" not in res.output


def test_unreadable_subdirectory_by_its_permissions_11(tmp_path: Path, make_episode: Any,
                                                       unprivileged_cli: Any) -> None:
    # A real chmod 0, met by a process that obeys permission bits (as root: without the override).
    d = tmp_path / "in"
    (d / "locked").mkdir(parents=True)
    make_episode(d / "good.mcap")
    (d / "locked").chmod(0)
    try:
        res = unprivileged_cli("ingest", str(d), "--store", str(tmp_path / "s"), "--jobs", "1")
    finally:
        (d / "locked").chmod(0o755)
    assert res.returncode == 3, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    assert (f"{d / 'locked'}: cannot read directory (Permission denied); its files were not ingested"
            in res.stdout + res.stderr)
    assert ingest_paths([d], tmp_path / "s").files[0].action == "skipped", "the readable file was ingested"


def test_fifo_and_device_are_named_for_what_they_are_11(tmp_path: Path, make_episode: Any) -> None:
    d = tmp_path / "in"
    d.mkdir()
    make_episode(d / "good.mcap")
    os.mkfifo(d / "pipe.mcap")  # inside a walked directory: opening it would block for ever
    os.mkfifo(tmp_path / "named.mcap")
    report = ingest_paths([d, tmp_path / "named.mcap", "/dev/zero", tmp_path / "nope"], tmp_path / "s")
    errors = {f.path: f.error for f in report.files if f.action == "quarantined"}
    assert errors == {
        str(d / "pipe.mcap"): f"{d / 'pipe.mcap'}: not a regular file (a named pipe)",
        str(tmp_path / "named.mcap"): f"{tmp_path / 'named.mcap'}: not a regular file (a named pipe)",
        "/dev/zero": "/dev/zero: not a regular file (a character device)",
        str(tmp_path / "nope"): f"{tmp_path / 'nope'}: no such file or directory",
    }
    assert [Path(f.path).name for f in report.files if f.action == "ingested"] == ["good.mcap"]
    assert report.exit_code == 3
