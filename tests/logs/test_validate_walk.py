"""``loopgap validate`` walks its paths as ``loopgap ingest`` does (issue 11 follow-ups).

Regressions: the old rglob walk skipped an unreadable directory silently (exit 0) and let a named pipe or
``/dev/zero`` through to be opened, which blocks for ever on a pipe and never ends on the device.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.logs.validate import validate_paths


def _tree(tmp_path: Path, episode_factory: Any) -> Path:
    d = tmp_path / "in"
    (d / "locked").mkdir(parents=True)
    episode_factory(d / "good.mcap")
    episode_factory(d / "locked" / "hidden.mcap")
    return d


def test_unreadable_subdirectory_is_reported_and_exits_3(tmp_path: Path, episode_factory: Any,
                                                         deny_listing: Any) -> None:
    d = _tree(tmp_path, episode_factory)
    deny_listing(d / "locked")
    line = f"{d / 'locked'}: cannot read directory (Permission denied); its files were not validated"
    run = validate_paths([d])
    assert [(Path(r.path).name, r.ok) for r in run.files] == [("good.mcap", True)]
    assert run.unreadable == (line,)
    assert run.exit_code == 3
    res = CliRunner().invoke(cli, ["validate", str(d)])
    assert res.exit_code == 3, res.output
    assert f"unreadable {line}" in res.output.splitlines()
    assert "1 of 1 files valid" in res.output


def test_only_an_unreadable_subdirectory_is_not_called_empty(tmp_path: Path,
                                                             deny_listing: Any) -> None:
    d = tmp_path / "in"
    (d / "locked").mkdir(parents=True)
    deny_listing(d / "locked")
    res = CliRunner().invoke(cli, ["validate", str(d)])
    assert res.exit_code == 3, res.output
    assert "cannot read directory (Permission denied)" in res.output
    assert "contains no *.mcap" not in res.output


def test_an_invalid_file_outranks_an_unreadable_directory(tmp_path: Path, episode_factory: Any,
                                                          deny_listing: Any) -> None:
    d = _tree(tmp_path, episode_factory)
    (d / "bad.mcap").write_bytes(b"not mcap")
    deny_listing(d / "locked")
    assert validate_paths([d]).exit_code == 1


def test_unreadable_subdirectory_by_its_permissions(tmp_path: Path, episode_factory: Any,
                                                    unprivileged_cli: Any) -> None:
    # A real chmod 0, met by a process that obeys permission bits (as root: without the override).
    d = _tree(tmp_path, episode_factory)
    (d / "locked").chmod(0)
    try:
        res = unprivileged_cli("validate", str(d))
    finally:
        (d / "locked").chmod(0o755)
    out = res.stdout + res.stderr
    assert res.returncode == 3, out
    assert "Traceback" not in out
    assert out.count("cannot read directory (Permission denied)") == 1, out


def test_fifo_and_device_are_named_not_opened(tmp_path: Path, episode_factory: Any) -> None:
    d = tmp_path / "in"
    d.mkdir()
    episode_factory(d / "good.mcap")
    os.mkfifo(d / "pipe.mcap")  # inside a walked directory
    os.mkfifo(tmp_path / "named.mcap")
    # In a subprocess with a deadline: the old walk opened the pipe and blocked for ever.
    res = subprocess.run([sys.executable, "-m", "loopgap", "validate", "--json", str(d), str(tmp_path / "named.mcap"),
                          "/dev/zero"], capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 1, res.stderr
    errors = {r["path"]: r["errors"] for r in json.loads(res.stdout)}
    assert errors == {
        str((d / "good.mcap").resolve()): [],
        str(d / "pipe.mcap"): ["not a regular file (a named pipe)"],
        str(tmp_path / "named.mcap"): ["not a regular file (a named pipe)"],
        "/dev/zero": ["not a regular file (a character device)"],
    }
    assert "Traceback" not in res.stderr
