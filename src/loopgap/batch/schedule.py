"""When the batch job runs, and the long-lived loop that runs it (``loopgap schedule``).

A :class:`Schedule` fires at a fixed interval (``--every 15m``) or at the times of a crontab expression
(``--cron "*/15 * * * *"``, parsed by croniter, never by hand). :func:`run_schedule` runs one job at each fire
time, in this thread, so runs never overlap: a run that outlasts its slot makes the next fire the first slot
after it ends (missed slots are coalesced into that one run, as cron does not queue). A run that raises is
logged on one line and the schedule goes on. SIGTERM and SIGINT set a stop flag, which the job reads between
its stages (``should_stop``), and which ends the loop; a second SIGINT exits at once.

The loop is ours, with croniter only answering "the next fire time after t", so that the clock, the sleep and
the log can be injected: the tests run a day of schedule in milliseconds without sleeping.
"""

from __future__ import annotations

import math
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta, tzinfo
from pathlib import Path
from types import FrameType
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from croniter import CroniterBadDateError, croniter

from loopgap.errors import LoopgapError

#: Longest single sleep, in s: a stop request (SIGTERM) between runs is seen within this long.
SLICE_S = 1.0
#: Longest interval ``parse_every`` accepts, in s (a year): beyond it the datetimes overflow, and a schedule that
#: rare is a cron expression.
MAX_EVERY_S = 366 * 86400.0
#: Seconds per unit of ``parse_every``.
_UNITS = {"d": 86400.0, "h": 3600.0, "m": 60.0, "s": 1.0}
_NUMBER = r"\d+(?:\.\d+)?"
_TERM = re.compile(rf"({_NUMBER})([dhms])")
_EXAMPLES = "e.g. 15m, 30s, 2h, 1h30m, or 90 for seconds"


def parse_every(text: str) -> float:
    """The interval ``text`` in seconds: ``"15m"``, ``"30s"``, ``"2h"``, ``"1d"``, ``"1h30m"``, ``"90"`` (bare
    seconds), ``"1.5h"``.

    Raises:
        ValueError: One line saying why, for anything else (units out of order or repeated, zero, negative,
            over a year).
    """
    s = text.strip().lower().replace(" ", "")
    if re.fullmatch(_NUMBER, s):
        seconds = float(s)
    elif re.fullmatch(rf"(?:{_NUMBER}[dhms])+", s):
        terms = _TERM.findall(s)
        units = [u for _, u in terms]
        if units != sorted(set(units), key="dhms".index):
            raise ValueError(f"{text!r}: each unit once, largest first ({_EXAMPLES})")
        seconds = sum(float(n) * _UNITS[u] for n, u in terms)
    else:
        raise ValueError(f"{text!r} is not an interval ({_EXAMPLES})")
    if not seconds > 0:
        raise ValueError(f"{text!r} is not a positive interval ({_EXAMPLES})")
    if seconds > MAX_EVERY_S:
        raise ValueError(f"{text!r} is more than a year; use --cron for a schedule that rare")
    return seconds


def format_every(seconds: float) -> str:
    """``seconds`` in the units :func:`parse_every` reads (``5400`` -> ``"1h30m"``)."""
    if seconds != int(seconds):
        return f"{seconds:g}s"
    rest, out = int(seconds), []
    for unit, size in _UNITS.items():
        n, rest = divmod(rest, int(size))
        if n:
            out.append(f"{n}{unit}")
    return "".join(out)


#: croniter's aliases (``@reboot`` is cron's, not a time).
ALIASES = ("@yearly", "@annually", "@monthly", "@weekly", "@daily", "@midnight", "@hourly")


def _check_cron(expr: str) -> str:
    expr = " ".join(expr.split())
    if expr.startswith("@"):
        if expr.lower() not in ALIASES:
            raise ValueError(f"{expr!r} is not a cron alias (one of {', '.join(ALIASES)})")
    # Five fields, as in a crontab: croniter would also take a sixth, which it reads as seconds where Quartz and
    # Spring read their first field as seconds; refusing it keeps one meaning.
    elif len(expr.split()) != 5:
        raise ValueError(f"{expr!r} is not a cron expression: it needs five fields (minute hour day-of-month "
                         "month day-of-week), e.g. '*/15 * * * *', or an alias such as '@hourly'")
    try:
        # The first fire time, too: '0 0 31 2 *' parses but never fires.
        croniter(expr, datetime.now(UTC)).get_next(datetime)
    except (ValueError, KeyError) as exc:
        problem = str(exc).strip().rstrip(".") or type(exc).__name__
        if isinstance(exc, CroniterBadDateError):
            problem = "it never fires"
        raise ValueError(f"{expr!r} is not a cron expression ({problem}; e.g. '*/15 * * * *')") from None
    return expr


@dataclass(frozen=True)
class Schedule:
    """When the job fires: every ``every_s`` seconds, or at the times of the crontab expression ``cron``.

    Build one with :meth:`every` or :meth:`from_cron`. An interval's slots are counted from ``anchor`` (the
    first run, which :func:`run_schedule` sets to its start), so a run that ends late does not shift later
    slots; without an anchor the next slot is one interval after the time asked. Cron times are read in the
    time zone of the datetime given to :meth:`next_after` (:func:`local_now` gives the machine's, as cron uses),
    summer time included.

    Attributes:
        every_s: Interval in seconds, or None.
        cron: Crontab expression (five fields, or an alias such as ``@hourly``), or None.
        anchor: First slot of an interval schedule.
    """

    every_s: float | None = None
    cron: str | None = None
    anchor: datetime | None = None

    def __post_init__(self) -> None:
        if (self.every_s is None) == (self.cron is None):
            raise ValueError("a schedule is an interval or a cron expression, not both or neither")
        if self.every_s is not None and not (math.isfinite(self.every_s) and self.every_s > 0):
            raise ValueError(f"interval {self.every_s!r} s is not a positive number")
        if self.cron is not None:
            object.__setattr__(self, "cron", _check_cron(self.cron))

    @classmethod
    def every(cls, interval: str | float) -> Schedule:
        """An interval schedule from ``"15m"`` (see :func:`parse_every`) or a number of seconds."""
        return cls(every_s=parse_every(interval) if isinstance(interval, str) else float(interval))

    @classmethod
    def from_cron(cls, expr: str) -> Schedule:
        """A cron schedule; ValueError (one line) if croniter does not accept ``expr``."""
        return cls(cron=expr)

    def next_after(self, t: datetime) -> datetime:
        """The first fire time strictly after ``t`` (in ``t``'s time zone)."""
        if self.cron is not None:
            nxt: datetime = croniter(self.cron, t).get_next(datetime)
            return nxt
        assert self.every_s is not None
        anchor = self.anchor or t
        # Counted in UTC: an aware local datetime plus a timedelta adds wall-clock time, which is an hour off
        # across a change to or from summer time.
        a, u = _utc(anchor), _utc(t)
        k = max(0, math.floor((u - a).total_seconds() / self.every_s) + 1)
        nxt = a + timedelta(seconds=k * self.every_s)
        while nxt <= u:  # float rounding at an exact slot
            k += 1
            nxt = a + timedelta(seconds=k * self.every_s)
        return nxt.astimezone(t.tzinfo) if t.tzinfo is not None else nxt

    def describe(self) -> str:
        """``every 15m`` or ``cron '*/15 * * * *'``."""
        if self.cron is not None:
            return f"cron '{self.cron}'"
        assert self.every_s is not None
        return f"every {format_every(self.every_s)}"


def _utc(t: datetime) -> datetime:
    return t.astimezone(UTC) if t.tzinfo is not None else t


def local_zone() -> tzinfo:
    """The machine's time zone, as cron reads it: ``$TZ``, else the zone ``/etc/localtime`` links to, else the
    current UTC offset (fixed: summer time is then not followed)."""
    names = [os.environ.get("TZ", "").removeprefix(":")]
    try:
        link = str(Path("/etc/localtime").readlink())
    except OSError:
        pass
    else:
        parts = Path(link).parts
        if "zoneinfo" in parts:
            names.append("/".join(parts[parts.index("zoneinfo") + 1:]))
    for name in names:
        if name:
            try:
                return ZoneInfo(name)
            except (ZoneInfoNotFoundError, ValueError):
                continue
    fixed = datetime.now().astimezone().tzinfo
    return fixed if fixed is not None else UTC


def local_now() -> datetime:
    """Now, in :func:`local_zone` (the default clock of :func:`run_schedule`)."""
    return datetime.now(local_zone())


def stamp(t: datetime) -> str:
    """``t`` as ISO 8601 to the second, with its offset (``2026-12-20T05:31:07+00:00``)."""
    return t.isoformat(timespec="seconds")


def _print(line: str) -> None:
    print(line, flush=True)


class _Stop:
    """The stop flag: set by SIGTERM/SIGINT (or a caller's event); calling it answers ``should_stop``."""

    def __init__(self, event: threading.Event | None) -> None:
        self.event = event if event is not None else threading.Event()
        self.signal: str | None = None
        self.running = False

    def __call__(self) -> bool:
        return self.event.is_set()

    def handle(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if signum == signal.SIGINT and self.event.is_set() and self.running:
            raise KeyboardInterrupt  # the second Ctrl-C: the user does not want to wait for the stage
        self.signal = self.signal or name
        self.event.set()
        if self.running:
            again = "; Ctrl-C again to exit at once" if signum == signal.SIGINT else ""
            # os.write, not print: a handler that prints while the interrupted code prints raises "reentrant call".
            os.write(2, f"loopgap: schedule: {name}: stopping after the current stage{again}\n".encode())


@contextmanager
def _signals(stop: _Stop) -> Iterator[None]:
    """SIGTERM and SIGINT set ``stop`` while inside, in the main thread only (elsewhere Python cannot install
    handlers, and the caller stops the loop through its event); the previous handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, stop.handle) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    # loopgap's own errors are sentences for the user; anything else is a bug, named by its type.
    if isinstance(exc, LoopgapError) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _describe(result: object) -> str:
    if isinstance(result, str):
        return result
    status, ran = getattr(result, "status", None), getattr(result, "ran", None)
    if isinstance(status, str) and ran is not None:
        return f"{status}: ran {', '.join(ran) or 'nothing'}"
    return "ok"


def run_schedule(schedule: Schedule | None, run: Callable[[Callable[[], bool]], object], *, once: bool = False,
                 now: Callable[[], datetime] = local_now, sleep: Callable[[float], None] = time.sleep,
                 log: Callable[[str], None] = _print, log_error: Callable[[str], None] | None = None,
                 max_runs: int | None = None, stop: threading.Event | None = None) -> int:
    """Run ``run(should_stop)`` at each fire time of ``schedule``, never two at once, until stopped.

    An interval schedule runs at once and then every interval after that first start; a cron schedule waits
    for its first fire time. After each run the next fire is the first slot after the run ended: slots missed
    while it ran are coalesced, and the log line says how many. Each run logs one line (start, result, time
    taken, next fire); a run that raises logs its error on one line through ``log_error`` and the schedule goes
    on. SIGTERM or SIGINT (in the main thread) set the stop flag: ``should_stop()`` then returns True, so the job
    stops after its current stage, and the loop ends instead of sleeping on; a second SIGINT during a run raises
    KeyboardInterrupt at once.

    Args:
        schedule: When to run; None only with ``once``.
        run: The job; it gets ``should_stop`` and returns a result (a str is logged as is, an object with
            ``status`` and ``ran`` as those; anything else as ``ok``).
        once: Run once now and return (for cron and systemd timers, which do the scheduling).
        now: The clock (aware datetimes; the default is the local zone's, in which cron fields are read).
        sleep: Sleeps that many seconds (called with at most :data:`SLICE_S`).
        log: Gets each line of the schedule and its runs.
        log_error: Gets each failed run's error line (default: ``log``).
        max_runs: Return after this many runs.
        stop: An event that stops the loop like a signal (for callers in other threads).

    Returns:
        The exit code: 0, or 1 if ``once`` and the run failed.
    """
    if schedule is None and not once:
        raise ValueError("run_schedule needs a schedule unless once=True")
    error = log_error or log
    flag = _Stop(stop)
    with _signals(flag):
        if once or schedule is None:
            ok, _ = _run_one(run, flag, 1, now, log, error, None, None)
            return 0 if ok else 1
        start = now()
        if schedule.every_s is not None:
            schedule = replace(schedule, anchor=start)
            fire = start
        else:
            fire = schedule.next_after(start)
        when = "now" if fire == start else f"at {stamp(fire)}"
        log(f"schedule: {schedule.describe()}, first run {when}; SIGTERM or Ctrl-C stops it after the current stage")
        runs = 0
        while not flag() and (max_runs is None or runs < max_runs):
            if not _sleep_until(fire, now, sleep, flag):
                break
            runs += 1
            _, ended = _run_one(run, flag, runs, now, log, error, schedule, fire)
            fire = schedule.next_after(ended)
        why = f" ({flag.signal})" if flag.signal else ""
        log(f"schedule: stopped{why} after {runs} run(s)")
        return 0


def _sleep_until(t: datetime, now: Callable[[], datetime], sleep: Callable[[float], None], stop: _Stop) -> bool:
    """Sleep in slices until ``t``; False if stopped first."""
    while not stop():
        left = (t - now()).total_seconds()
        if left <= 0:
            return True
        sleep(min(left, SLICE_S))
    return False


def _missed(schedule: Schedule, fire: datetime, end: datetime) -> int:
    """Slots after ``fire`` that passed before ``end`` (counted up to 1000)."""
    n, t = 0, schedule.next_after(fire)
    while t <= end and n < 1000:
        n, t = n + 1, schedule.next_after(t)
    return n


def _run_one(run: Callable[[Callable[[], bool]], object], stop: _Stop, n: int, now: Callable[[], datetime],
             log: Callable[[str], None], error: Callable[[str], None], schedule: Schedule | None,
             fire: datetime | None) -> tuple[bool, datetime]:
    """One run and its log line: whether it succeeded (False if it raised), and when it ended."""
    started = now()
    stop.running = True
    try:
        result: object = run(stop)
        failure = None
    except Exception as exc:  # the schedule outlives a failed run: its error is the log line
        failure = _one_line(exc)
    finally:
        stop.running = False
    ended = now()
    took = f"in {(ended - started).total_seconds():.1f} s"
    tail = ""
    if schedule is not None and fire is not None and not stop():
        missed = _missed(schedule, fire, ended)
        skipped = f" ({missed} slot(s) passed during the run, coalesced into the next)" if missed else ""
        tail = f"; next run at {stamp(schedule.next_after(ended))}{skipped}"
    if failure is not None:
        log(f"{stamp(started)} run {n} failed {took}{tail}")
        error(f"loopgap: error: schedule: run {n} (started {stamp(started)}): {failure}")
        return False, ended
    log(f"{stamp(started)} run {n} {_describe(result)} {took}{tail}")
    return True, ended
