"""``loopgap schedule``: its usage errors are one line naming the option, and ``--once`` against a store another
process is writing exits 1 with the lock's message (the loop itself: tests/batch/test_schedule.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from loopgap.cli import main
from loopgap.store.lock import store_lock


def _usage_error(args: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(["schedule", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.endswith(" (see 'loopgap schedule -h')\n"), err
    return err.strip()


@pytest.mark.parametrize(("args", "message"), [
    ([], "give --every INTERVAL or --cron EXPR (or --once)"),
    (["--every", "15m", "--cron", "*/15 * * * *"], "give --every or --cron, not both"),
    (["--once", "--every", "15m"], "--once runs the job once now; it takes no --every or --cron"),
    (["--every", "15x"], "Invalid value for '--every': '15x' is not an interval"),
    (["--every", "0s"], "Invalid value for '--every': '0s' is not a positive interval"),
    (["--cron", "*/15 * * *"], "Invalid value for '--cron': '*/15 * * *' is not a cron expression: it needs five "
                               "fields"),
    (["--cron", "0 25 * * *"], "Invalid value for '--cron': '0 25 * * *' is not a cron expression"),
    (["--every", "15m", "--jobs", "-1"], "Invalid value for '--jobs' / '-j': -1 is not in the range x>=0"),
])
def test_usage_errors_are_one_line(args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert _usage_error(args, capsys).startswith(f"loopgap: error: schedule: {message}")


def test_once_on_a_store_being_written_exits_1_naming_the_holder(tmp_path: Path) -> None:
    store = tmp_path / "store"
    store.mkdir()
    with store_lock(store):
        res = subprocess.run([sys.executable, "-m", "loopgap", "schedule", "--once", "--store", str(store)],
                             capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 1, res
    assert res.stderr.count("\n") == 1, res.stderr
    assert res.stderr.startswith("loopgap: error: schedule: run 1 (started "), res.stderr
    assert f"another loopgap process is writing this store: pid {os.getpid()} on host " in res.stderr
    assert res.stderr.rstrip().endswith("pass --wait to wait for it"), res.stderr
    assert " run 1 failed in " in res.stdout and "next run" not in res.stdout, res.stdout
