"""The schedule (loopgap.batch.schedule): intervals, cron times through croniter, and the loop, on an injected
clock (no test sleeps), plus one real ``loopgap schedule`` process stopped by SIGTERM."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import pytest
from croniter import croniter

from loopgap.batch.schedule import SLICE_S, Schedule, format_every, parse_every, run_schedule
from loopgap.errors import StoreError

T0 = datetime(2026, 12, 20, 5, 31, 7, tzinfo=UTC)


# --- parse_every ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "seconds"), [
    ("15m", 900), ("30s", 30), ("2h", 7200), ("1h30m", 5400), ("90", 90), ("1d", 86400), ("1.5h", 5400),
    ("1d2h3m4s", 86400 + 7200 + 180 + 4), (" 15M ", 900), ("0.5s", 0.5), ("1h 30m", 5400),
])
def test_parse_every(text: str, seconds: float) -> None:
    assert parse_every(text) == seconds


@pytest.mark.parametrize(("text", "problem"), [
    ("", "is not an interval"), ("m", "is not an interval"), ("5x", "is not an interval"),
    ("-5m", "is not an interval"), ("1e3", "is not an interval"), ("nan", "is not an interval"),
    ("inf", "is not an interval"), ("15 minutes", "is not an interval"),
    ("0", "is not a positive interval"), ("0m", "is not a positive interval"), ("0h0m", "is not a positive interval"),
    ("30m1h", "each unit once, largest first"), ("1h1h", "each unit once, largest first"),
    ("367d", "more than a year"),
])
def test_parse_every_refuses(text: str, problem: str) -> None:
    with pytest.raises(ValueError, match=problem) as info:
        parse_every(text)
    assert "\n" not in str(info.value)
    assert repr(text) in str(info.value), "the message quotes what was given"


@pytest.mark.parametrize("seconds", [1, 30, 90, 900, 5400, 86400 + 61, 0.5])
def test_format_every_reads_back(seconds: float) -> None:
    assert parse_every(format_every(seconds)) == seconds


# --- Schedule ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("expr", ["*/15 * * * *", "30 2 * * *", "0 9-17 * * mon-fri", "5,35 */2 1-7 * *",
                                  "@hourly", "@daily", "0 0 29 2 *"])
def test_cron_times_are_croniters(expr: str) -> None:
    # The schedule must not drift from croniter's own answer over many fires: each next_after from the last
    # fire time, against one croniter iterator from the start.
    s = Schedule.from_cron(expr)
    it = croniter(expr, T0)
    t = T0
    for _ in range(40):
        t = s.next_after(t)
        assert t == it.get_next(datetime)


def test_cron_next_times_by_hand() -> None:
    s = Schedule.from_cron("*/15 * * * *")
    assert s.next_after(T0) == datetime(2026, 12, 20, 5, 45, tzinfo=UTC)
    # Strictly after: at a fire time, the next one.
    assert s.next_after(datetime(2026, 12, 20, 5, 45, tzinfo=UTC)) == datetime(2026, 12, 20, 6, 0, tzinfo=UTC)
    assert Schedule.from_cron("30 2 * * *").next_after(T0) == datetime(2026, 12, 21, 2, 30, tzinfo=UTC)


def test_cron_follows_summer_time_of_the_clock_zone() -> None:
    # Berlin, 29 March 2026: 02:00 CET jumps to 03:00 CEST. An hourly job after 00:30 fires at 01:00 CET,
    # then 03:00 CEST (one real hour later; 02:00 does not exist that night).
    berlin = ZoneInfo("Europe/Berlin")
    s = Schedule.from_cron("0 * * * *")
    first = s.next_after(datetime(2026, 3, 29, 0, 30, tzinfo=berlin))
    second = s.next_after(first)
    assert first.isoformat() == "2026-03-29T01:00:00+01:00"
    assert second.isoformat() == "2026-03-29T03:00:00+02:00"
    assert second.astimezone(UTC) - first.astimezone(UTC) == timedelta(hours=1)


def test_interval_slots_count_real_time_across_summer_time() -> None:
    # Every hour from 01:30 CET: the next slot is one real hour later, 03:30 CEST. Adding a timedelta to the
    # aware local datetime would give 02:30, a time that does not exist that night.
    berlin = ZoneInfo("Europe/Berlin")
    anchor = datetime(2026, 3, 29, 1, 30, tzinfo=berlin)
    s = Schedule(every_s=3600, anchor=anchor)
    nxt = s.next_after(anchor)
    assert nxt.isoformat() == "2026-03-29T03:30:00+02:00"


def test_interval_slots_are_counted_from_the_anchor() -> None:
    s = Schedule(every_s=600, anchor=T0)
    assert s.next_after(T0) == T0 + timedelta(minutes=10)
    assert s.next_after(T0 + timedelta(minutes=10)) == T0 + timedelta(minutes=20)  # strictly after a slot
    assert s.next_after(T0 + timedelta(minutes=34, seconds=59)) == T0 + timedelta(minutes=40)
    assert Schedule.every("10m").next_after(T0) == T0 + timedelta(minutes=10)  # no anchor: from the time asked


@pytest.mark.parametrize(("expr", "problem"), [
    ("* * * *", "needs five fields"), ("* * * * * *", "needs five fields"), ("banana", "needs five fields"),
    ("61 * * * *", "out of range"), ("*/0 * * * *", "is not a cron expression"), ("0 0 31 2 *", "never fires"),
    ("@reboot", "not a cron alias"), ("* * * * mon-funday", "is not a cron expression"),
])
def test_bad_cron_is_one_line(expr: str, problem: str) -> None:
    with pytest.raises(ValueError, match=problem) as info:
        Schedule.from_cron(expr)
    assert "\n" not in str(info.value)


def test_schedule_is_one_kind() -> None:
    with pytest.raises(ValueError, match="not both or neither"):
        Schedule()
    with pytest.raises(ValueError, match="not both or neither"):
        Schedule(every_s=60, cron="* * * * *")
    assert Schedule.every("1h30m").describe() == "every 1h30m"
    assert Schedule.from_cron(" */15  * * * * ").describe() == "cron '*/15 * * * *'"


# --- run_schedule on an injected clock -----------------------------------------------------------------------


class Clock:
    """A clock that only moves when slept on or when a fake run takes time."""

    def __init__(self, t: datetime = T0) -> None:
        self.t = t
        self.slices: list[float] = []

    def now(self) -> datetime:
        return self.t

    def sleep(self, s: float) -> None:
        assert 0 < s <= SLICE_S, s
        self.slices.append(s)
        self.t += timedelta(seconds=s)

    def advance(self, s: float) -> None:
        self.t += timedelta(seconds=s)


class Runs:
    """A fake job: records its (start, end), takes ``takes[i]`` seconds, raises where ``fail[i]``."""

    def __init__(self, clock: Clock, takes: list[float] | None = None, fail: set[int] | None = None) -> None:
        self.clock, self.takes, self.fail = clock, takes or [], fail or set()
        self.spans: list[tuple[datetime, datetime]] = []
        self.stops: list[bool] = []

    def __call__(self, should_stop: Callable[[], bool]) -> str:
        i = len(self.spans)
        start = self.clock.now()
        self.clock.advance(self.takes[i] if i < len(self.takes) else 2.0)
        self.spans.append((start, self.clock.now()))
        self.stops.append(should_stop())
        if i in self.fail:
            raise StoreError("/s", f"injected failure {i}")
        return f"ok: fake run {i}"


def _loop(schedule: Schedule, runs: Runs, clock: Clock, **kw: object) -> tuple[int, list[str], list[str]]:
    lines: list[str] = []
    errors: list[str] = []
    code = run_schedule(schedule, runs, now=clock.now, sleep=clock.sleep, log=lines.append,
                        log_error=errors.append, **kw)  # type: ignore[arg-type]
    return code, lines, errors


def test_an_interval_runs_at_once_then_every_interval() -> None:
    clock = Clock()
    runs = Runs(clock, takes=[2.0, 3.0])
    code, lines, errors = _loop(Schedule.every("10s"), runs, clock, max_runs=2)
    assert code == 0 and not errors
    assert [s for s, _ in runs.spans] == [T0, T0 + timedelta(seconds=10)]
    assert lines[0] == "schedule: every 10s, first run now; SIGTERM or Ctrl-C stops it after the current stage"
    assert lines[1] == ("2026-12-20T05:31:07+00:00 run 1 ok: fake run 0 in 2.0 s; next run at "
                        "2026-12-20T05:31:17+00:00")
    assert lines[2].startswith("2026-12-20T05:31:17+00:00 run 2 ok: fake run 1 in 3.0 s; next run at ")
    assert lines[-1] == "schedule: stopped after 2 run(s)"
    assert all(s <= SLICE_S for s in clock.slices) and len(clock.slices) >= 8, "8 s of waiting, in slices"


def test_a_failed_run_is_one_line_and_the_schedule_goes_on() -> None:
    clock = Clock()
    runs = Runs(clock, fail={0})
    code, lines, errors = _loop(Schedule.every("1s"), runs, clock, max_runs=2)
    assert code == 0, "a failed run does not stop the schedule, nor set its exit code"
    assert len(runs.spans) == 2
    assert errors == ["loopgap: error: schedule: run 1 (started 2026-12-20T05:31:07+00:00): store /s: injected "
                      "failure 0"]
    assert lines[1].startswith("2026-12-20T05:31:07+00:00 run 1 failed in 2.0 s; next run at ")
    assert " run 2 ok: fake run 1 " in lines[2]


def test_an_unexpected_exception_is_named_by_its_type() -> None:
    clock = Clock()

    def run(should_stop: Callable[[], bool]) -> None:
        raise ZeroDivisionError("division by zero\nsecond line")

    errors: list[str] = []
    assert run_schedule(None, run, once=True, now=clock.now, sleep=clock.sleep, log=lambda _: None,
                        log_error=errors.append) == 1
    assert errors == ["loopgap: error: schedule: run 1 (started 2026-12-20T05:31:07+00:00): ZeroDivisionError: "
                      "division by zero"]


def test_an_overrunning_run_does_not_overlap_and_missed_slots_are_coalesced() -> None:
    clock = Clock()
    runs = Runs(clock, takes=[25.0, 1.0, 1.0])
    code, lines, _ = _loop(Schedule.every("10s"), runs, clock, max_runs=3)
    starts = [s for s, _ in runs.spans]
    # Slots at 0, 10, 20, 30, 40: the first run ends at 25, so 10 and 20 are missed and 30 runs once.
    assert starts == [T0, T0 + timedelta(seconds=30), T0 + timedelta(seconds=40)]
    assert all(runs.spans[i][1] <= runs.spans[i + 1][0] for i in range(2)), "no run starts before the last ends"
    assert lines[1].endswith("next run at 2026-12-20T05:31:37+00:00 (2 slot(s) passed during the run, coalesced "
                             "into the next)")
    assert "passed during the run" not in lines[2]


def test_a_cron_schedule_waits_for_its_first_time_and_coalesces_like_cron() -> None:
    clock = Clock()
    runs = Runs(clock, takes=[40 * 60.0, 60.0])
    expr = "*/15 * * * *"
    code, lines, _ = _loop(Schedule.from_cron(expr), runs, clock, max_runs=2)
    first = croniter(expr, T0).get_next(datetime)  # 05:45
    end_first = first + timedelta(minutes=40)  # 06:25: 06:00 and 06:15 passed
    assert [s for s, _ in runs.spans] == [first, croniter(expr, end_first).get_next(datetime)]
    assert runs.spans[1][0] == datetime(2026, 12, 20, 6, 30, tzinfo=UTC)
    assert lines[0] == ("schedule: cron '*/15 * * * *', first run at 2026-12-20T05:45:00+00:00; SIGTERM or Ctrl-C "
                        "stops it after the current stage")
    assert "(2 slot(s) passed during the run" in lines[1]


def test_sigterm_during_a_run_is_what_should_stop_returns_and_ends_the_loop() -> None:
    clock = Clock()
    before = signal.getsignal(signal.SIGTERM)
    seen: list[bool] = []

    def run(should_stop: Callable[[], bool]) -> str:
        seen.append(should_stop())
        signal.raise_signal(signal.SIGTERM)  # handled by the schedule, as `kill PID` would be
        seen.append(should_stop())
        return "stopped: ran ingest"

    lines: list[str] = []
    code = run_schedule(Schedule.every("1s"), run, now=clock.now, sleep=clock.sleep, log=lines.append)
    assert code == 0
    assert seen == [False, True], "the job sees the request between its stages"
    assert lines[-1] == "schedule: stopped (SIGTERM) after 1 run(s)"
    assert "next run" not in lines[1], "a stopping schedule announces no next run"
    assert signal.getsignal(signal.SIGTERM) == before, "the previous handler is back"


def test_a_stop_while_waiting_is_seen_within_one_slice() -> None:
    clock = Clock()
    runs = Runs(clock)
    after: list[int] = []

    def sleep(s: float) -> None:
        clock.sleep(s)
        if len(clock.slices) == 5:
            signal.raise_signal(signal.SIGINT)
        if len(clock.slices) > 5:
            after.append(1)

    lines: list[str] = []
    code = run_schedule(Schedule.every("1h"), runs, now=clock.now, sleep=sleep, log=lines.append)
    assert code == 0 and len(runs.spans) == 1
    assert not after, "no further sleep after the signal"
    assert lines[-1] == "schedule: stopped (SIGINT) after 1 run(s)"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_second_sigint_during_a_run_exits_at_once() -> None:
    clock = Clock()

    def run(should_stop: Callable[[], bool]) -> str:
        signal.raise_signal(signal.SIGINT)
        assert should_stop()
        signal.raise_signal(signal.SIGINT)
        raise AssertionError("not reached: the second Ctrl-C raises KeyboardInterrupt")

    with pytest.raises(KeyboardInterrupt):
        run_schedule(Schedule.every("1s"), run, now=clock.now, sleep=clock.sleep, log=lambda _: None)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_outside_the_main_thread_no_handler_is_installed_and_an_event_stops_it() -> None:
    clock = Clock()
    stop = threading.Event()
    handlers: list[object] = []
    main_handler = signal.getsignal(signal.SIGTERM)

    def run(should_stop: Callable[[], bool]) -> str:
        handlers.append(signal.getsignal(signal.SIGTERM))
        stop.set()
        assert should_stop()
        return "ok"

    codes: list[int] = []
    t = threading.Thread(target=lambda: codes.append(run_schedule(
        Schedule.every("1s"), run, now=clock.now, sleep=clock.sleep, log=lambda _: None, stop=stop)))
    t.start()
    t.join(10)
    assert codes == [0]
    assert handlers == [main_handler]


def test_once_runs_now_and_returns_its_exit_code() -> None:
    clock = Clock()
    ok = Runs(clock)
    lines: list[str] = []
    assert run_schedule(None, ok, once=True, now=clock.now, sleep=clock.sleep, log=lines.append) == 0
    assert len(ok.spans) == 1 and not clock.slices, "no waiting"
    assert lines == ["2026-12-20T05:31:07+00:00 run 1 ok: fake run 0 in 2.0 s"]
    failing = Runs(clock, fail={0})
    errors: list[str] = []
    assert run_schedule(Schedule.every("15m"), failing, once=True, now=clock.now, sleep=clock.sleep,
                        log=lambda _: None, log_error=errors.append) == 1
    assert len(failing.spans) == 1 and len(errors) == 1
    with pytest.raises(ValueError, match="needs a schedule"):
        run_schedule(None, ok)


def test_results_are_described() -> None:
    class Report:
        status = "stopped"
        ran = ("ingest", "match")

    clock = Clock()
    lines: list[str] = []
    run_schedule(None, lambda _: Report(), once=True, now=clock.now, sleep=clock.sleep, log=lines.append)
    run_schedule(None, lambda _: None, once=True, now=clock.now, sleep=clock.sleep, log=lines.append)
    assert lines == ["2026-12-20T05:31:07+00:00 run 1 stopped: ran ingest, match in 0.0 s",
                     "2026-12-20T05:31:07+00:00 run 1 ok in 0.0 s"]


# --- a real process ------------------------------------------------------------------------------------------


def _wait_for(path: Path, proc: subprocess.Popen[str], count: int, timeout: float) -> list[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        lines = [ln for ln in path.read_text().splitlines() if re.match(r"\S+ run \d+ ", ln)]
        if len(lines) >= count:
            return lines
        assert proc.poll() is None, f"loopgap schedule exited early ({proc.returncode}): {path.read_text()}"
        time.sleep(0.1)
    raise AssertionError(f"fewer than {count} runs in {timeout} s: {path.read_text()}")


@pytest.mark.slow
def test_loopgap_schedule_runs_twice_picks_up_new_logs_and_stops_on_sigterm(
        sim_logs: tuple[Path, Path], log_dir: Path, tmp_path: Path) -> None:
    from loopgap.store.runs import read_runs

    store = tmp_path / "store"
    config = tmp_path / "loopgap.toml"
    config.write_text(f'[ingest]\nlog_dirs = ["{log_dir}"]\n[correlate]\nn_resamples = 100\nmethods = ["pearson"]\n'
                      'outcomes = ["DS", "collisions"]\n[metrics]\ncorrelated_classes = []\n'
                      '[report]\nfigure_dpi = 50\nfigure_formats = ["png"]\nsummary_metrics = ["NDS", "AP"]\n')
    out, err = tmp_path / "out.txt", tmp_path / "err.txt"
    with out.open("w") as o, err.open("w") as e:
        proc = subprocess.Popen([sys.executable, "-m", "loopgap", "--config", str(config), "schedule", "--every",
                                 "1s", "--store", str(store)], stdout=o, stderr=e, text=True)
    try:
        first = _wait_for(out, proc, 1, 240)
        assert " run 1 ok: ran ingest, match, episode_metrics, aggregate, correlate, report (8 log(s) ingested, " \
               "8 episode(s) computed) in " in first[0], first
        # A log arriving between runs, written under another name and renamed into place (docs/operations.md),
        # is ingested by the next run, and only its episode computed.
        late = sorted(sim_logs[1].rglob("*.mcap"))[0]
        tmp = log_dir / (late.name + ".part")
        tmp.write_bytes(late.read_bytes())
        tmp.replace(log_dir / late.name)
        lines = _wait_for(out, proc, 3, 240)
        assert any("(1 log(s) ingested, 1 episode(s) computed)" in ln for ln in lines[1:]), lines
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = out.read_text()
    assert text.splitlines()[-1].startswith("schedule: stopped (SIGTERM) after "), text
    assert err.read_text() == "", err.read_text()
    runs = read_runs(store)
    assert len(runs) >= 3 and {r.trigger for r in runs} == {"schedule"}
    assert {r.status for r in runs} <= {"ok", "stopped"}
