"""The run log (issue 15): one record per run under ``<store>/runs/``, read back newest first, damaged files
skipped, and shown by ``loopgap status``."""

from __future__ import annotations

import dataclasses
import re
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from types import SimpleNamespace

import orjson
import pytest

from loopgap.cli.status import runs_spec
from loopgap.store.runs import RunRecord, append_run, new_run_id, read_runs, runs_dir, utc_stamp

T0 = datetime(2026, 12, 20, 5, 31, 7, tzinfo=UTC)


def _run(started: datetime, *, seconds: float = 3.0, status: str = "ok", error: str | None = None,
         run_id: str | None = None, **kw: object) -> RunRecord:
    fields: dict[str, object] = dict(
        run_id=run_id or new_run_id(started), trigger="schedule", started_at=utc_stamp(started),
        ended_at=utc_stamp(started + timedelta(seconds=seconds)), status=status,
        ran=("ingest", "match", "episode_metrics", "aggregate", "correlate", "report"),
        rows={"matches": 1200, "episode_metrics": 96, "report": 7}, ingested=2, computed=4, error=error,
        host="build-1", pid=4242)
    fields.update(kw)
    return RunRecord(**fields)  # type: ignore[arg-type]


def test_a_record_round_trips(tmp_path: Path) -> None:
    record = _run(T0, status="failed", error="store /s: manifest entry a.json is damaged")
    path = append_run(tmp_path, record)
    assert path == tmp_path / "runs" / f"{record.run_id}.json"
    assert read_runs(tmp_path) == [record]
    assert orjson.loads(path.read_bytes())["ran"] == list(record.ran), "plain JSON for any reader"
    assert record.seconds == 3.0
    assert list(runs_dir(tmp_path).iterdir()) == [path], "no temporary left behind"


def test_newest_first_and_limit(tmp_path: Path) -> None:
    starts = [T0 + timedelta(minutes=m) for m in (30, 0, 45, 15)]
    for t in starts:
        append_run(tmp_path, _run(t))
    newest = sorted(starts, reverse=True)
    assert [r.started_at for r in read_runs(tmp_path)] == [utc_stamp(t) for t in newest]
    assert [r.started_at for r in read_runs(tmp_path, limit=2)] == [utc_stamp(t) for t in newest[:2]]
    assert read_runs(tmp_path, limit=0) == [] and read_runs(tmp_path / "nowhere") == []


def test_runs_of_one_second_sort_by_start_not_by_pid(tmp_path: Path) -> None:
    # In one second, the ids of pids 99 and 1000 sort "-99-" after "-1000-": the name alone would put the
    # earlier run first.
    early = _run(T0 + timedelta(milliseconds=100), run_id="20261220T053107Z-99-0000", pid=99)
    late = _run(T0 + timedelta(milliseconds=900), run_id="20261220T053107Z-1000-0000", pid=1000)
    before = _run(T0 - timedelta(seconds=1))
    for r in (early, late, before):
        append_run(tmp_path, r)
    assert read_runs(tmp_path, limit=1) == [late]
    assert read_runs(tmp_path) == [late, early, before]


def test_damaged_files_are_skipped(tmp_path: Path) -> None:
    good = [_run(T0), _run(T0 + timedelta(hours=1))]
    for r in good:
        append_run(tmp_path, r)
    d = runs_dir(tmp_path)
    whole = orjson.dumps(dataclasses.asdict(_run(T0 + timedelta(hours=2))))
    (d / "20261220T073107Z-1-0001.json").write_bytes(whole[: len(whole) // 2])  # cut short
    (d / "20261220T073108Z-1-0002.json").write_bytes(b"")
    (d / "20261220T073109Z-1-0003.json").write_bytes(b"[1, 2]")
    wrong = {**orjson.loads(whole), "pid": "4242"}
    (d / "20261220T073110Z-1-0004.json").write_bytes(orjson.dumps(wrong))
    no_ran = {k: v for k, v in orjson.loads(whole).items() if k != "ran"}
    (d / "20261220T073111Z-1-0005.json").write_bytes(orjson.dumps(no_ran))
    (d / ".20261220T073112Z-1-0006.json.77.tmp").write_bytes(whole)  # a killed write's temporary
    assert read_runs(tmp_path) == good[::-1]
    assert read_runs(tmp_path, limit=1) == [good[1]], "the newest files are damaged: read on past them"
    later = {**orjson.loads(whole), "started_at": "2026-12-20T07:31:13Z", "note": "a later version's field"}
    (d / "20261220T073113Z-1-0007.json").write_bytes(orjson.dumps(later))
    assert read_runs(tmp_path, limit=1)[0].started_at == "2026-12-20T07:31:13Z", "unknown fields are ignored"


def test_ids_of_one_second_differ_and_a_record_is_never_rewritten(tmp_path: Path) -> None:
    ids = {new_run_id(T0) for _ in range(1000)}
    assert len(ids) == 1000
    a, b = _run(T0), _run(T0)
    assert a.run_id != b.run_id and a.run_id[:16] == b.run_id[:16] == "20261220T053107Z"
    append_run(tmp_path, a)
    append_run(tmp_path, b)
    assert {r.run_id for r in read_runs(tmp_path)} == {a.run_id, b.run_id}
    with pytest.raises(FileExistsError):
        append_run(tmp_path, dataclasses.replace(a, status="failed"))
    assert {r.status for r in read_runs(tmp_path)} == {"ok"}
    with pytest.raises(ValueError, match="not a file name"):
        append_run(tmp_path, dataclasses.replace(a, run_id="../escape"))


def test_stamps_and_ids_are_utc() -> None:
    plus2 = datetime(2026, 12, 20, 7, 31, 7, 250_000, tzinfo=UTC).astimezone(timezone(timedelta(hours=2)))
    assert utc_stamp(plus2) == "2026-12-20T07:31:07.250Z"
    assert re.fullmatch(r"20261220T073107Z-\d+-[0-9a-f]{4}", new_run_id(plus2))


def test_runs_table_columns() -> None:
    spec = runs_spec([_run(T0, seconds=185, status="failed", error="x" * 100), _run(T0, seconds=0.84)])
    assert [c.label for c in spec.columns] == ["started (UTC)", "took", "trigger", "status", "ran", "error"]
    assert [row[:2] for row in spec.cells()] == [["2026-12-20 05:31:07", "3m 05s"], ["2026-12-20 05:31:07", "0.8 s"]]
    assert spec.cells()[0][5] == "x" * 57 + "...", "the error is cut"
    assert "error" not in [c.label for c in runs_spec([_run(T0)]).columns], "no empty error column"


def test_status_shows_the_last_runs(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    root = store_kit.ingested(tmp_path / "store")
    code, out = store_kit.cli("status", "--store", str(root))
    assert code == 0 and out.splitlines()[-1] == "runs: none recorded yet", out
    for i in range(7):
        append_run(root, _run(T0 + timedelta(minutes=15 * i), seconds=2 + i))
    append_run(root, _run(T0 + timedelta(hours=3), seconds=12.4, status="failed", trigger="recompute",
                          ran=("ingest",), error="store /s: manifest entry a.json is damaged"))
    code, out = store_kit.cli("status", "--store", str(root))
    assert code == 0, out
    lines = out.splitlines()
    at = lines.index("last 5 runs")
    body = [line for line in lines[at:] if line.startswith("│")]
    assert len(body) == 5, out
    assert re.fullmatch(r"│ 2026-12-20 08:31:07 │ +12 s │ recompute │ failed +│ ingest +│ store /s: manifest entry "
                        r"a\.json is damaged │", body[0]), body[0]
    # The other four: the newest of the seven 15-minute runs from 05:31:07 (05:31 ... 07:01), newest first.
    assert [line.split("│")[1].strip() for line in body[1:]] == [f"2026-12-20 {t}:07"
                                                                 for t in ("07:01", "06:46", "06:31", "06:16")]
    assert re.search(r"│ +8 s │ schedule  │ ok +│", body[1]), body[1]
    assert "ingest, match, episode_metrics, aggregate, correlate, report" in body[1]


def test_a_killed_record_write_is_swept_by_the_next_recompute(tmp_path: Path) -> None:
    # A run killed inside append_run leaves its temporary (never a half record: the rename did not happen);
    # heal_derived, which every recompute calls under the lock, removes it and leaves the records.
    from loopgap.store.heal import heal_derived
    from loopgap.store.layout import temp_path

    kept = append_run(tmp_path, _run(T0))
    half = temp_path(runs_dir(tmp_path) / "20261220T060000Z-1-abcd.json")
    half.write_bytes(b'{"run_id": "2026')
    assert heal_derived(tmp_path) == 1
    assert not half.exists() and kept.exists() and len(read_runs(tmp_path)) == 1
