"""The Makefile's two install stamps (issue 13): ``make demo`` installs the runtime only, ``make test`` the dev
extras; ``demo`` then ``test`` installs the extras once, ``test`` then ``demo`` installs nothing.

Run against a fake virtual environment whose ``python`` and ``loopgap`` only log their arguments, so the test
checks what make would run, in seconds and without a network.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


@pytest.fixture
def project(tmp_path: Path) -> Path:
    for name in ("Makefile", "pyproject.toml", "constraints.txt"):
        shutil.copy(ROOT / name, tmp_path / name)
    bin_dir = tmp_path / "v" / "bin"
    bin_dir.mkdir(parents=True)
    for tool in ("python", "loopgap"):
        script = bin_dir / tool
        script.write_text(f'#!/bin/sh\necho "{tool} $*" >> "{tmp_path}/log"\n')
        script.chmod(0o755)
    # The venv predates the metadata, as after `python -m venv`, so only the stamps decide.
    old = time.time() - 3600
    for path in bin_dir.iterdir():
        os.utime(path, (old, old))
    return tmp_path


def _make(project: Path, target: str) -> list[str]:
    log = project / "log"
    log.write_text("")
    subprocess.run(["make", "-s", "VENV=v", target], cwd=project, check=True, capture_output=True, timeout=60)
    return log.read_text().splitlines()


def _installs(lines: list[str]) -> list[str]:
    return [line for line in lines if " pip install " in line]


def test_demo_installs_no_dev_extras_and_test_adds_them_once(project: Path) -> None:
    demo = _make(project, "demo")
    assert _installs(demo) == ["python -m pip install -q -c constraints.txt -e ."]
    assert demo[-1] == "loopgap demo"
    test = _installs(_make(project, "test"))
    assert test[0] == "python -m pip install -q -c constraints.txt -e .[dev]"
    assert any("--target v/opt/duckdb-cli-1.5 duckdb-cli==1.5.6" in line for line in test)
    assert _installs(_make(project, "test")) == []
    assert _installs(_make(project, "demo")) == []


def test_test_first_leaves_demo_nothing_to_install(project: Path) -> None:
    assert _installs(_make(project, "test"))
    assert _installs(_make(project, "demo")) == []


def test_test_passes_the_older_duckdb_cli_to_pytest(project: Path) -> None:
    out = subprocess.run(["make", "-n", "VENV=v", "test"], cwd=project, check=True, capture_output=True,
                         text=True).stdout
    assert f"LOOPGAP_DUCKDB_CLI_PREV={project}/v/opt/duckdb-cli-1.5/duckdb_cli/duckdb" in out


def test_changed_pins_reinstall_both(project: Path) -> None:
    _make(project, "test")
    later = time.time() + 60  # newer than both stamps whatever the file system's timestamp resolution
    os.utime(project / "constraints.txt", (later, later))
    assert _installs(_make(project, "demo")) == ["python -m pip install -q -c constraints.txt -e ."]
    assert _installs(_make(project, "test"))[0] == "python -m pip install -q -c constraints.txt -e .[dev]"
