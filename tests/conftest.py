"""Fixtures shared by more than one test package."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

#: Capabilities that let root ignore permission bits; dropped so that root meets them as any user does.
_OVERRIDES = "-dac_override,-dac_read_search,-fowner"
_SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture
def deny_listing(monkeypatch: pytest.MonkeyPatch) -> Callable[[Path], None]:
    """``deny_listing(d)``: listing ``d`` fails with EACCES from then on, as for a directory without read
    permission (the tests run as root, which ignores permissions)."""
    scandir = os.scandir

    def deny(locked: Path) -> None:
        def guarded(path: Any = ".") -> Any:
            if isinstance(path, str | os.PathLike) and Path(path) == locked:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
            return scandir(path)

        monkeypatch.setattr(os, "scandir", guarded)

    return deny


@pytest.fixture(scope="session")
def unprivileged_cli() -> Callable[..., subprocess.CompletedProcess[str]]:
    """``unprivileged_cli(*args, cwd=None)``: the real CLI in a fresh process that meets permission bits.

    The tests run as root, which reads and writes whatever the bits say; as root the CLI therefore runs under
    ``setpriv`` (util-linux, essential on Debian) without the capabilities that override them (and without
    the one that would let it chmod a file back). Output is 200 columns wide so that lines are not wrapped.
    """
    prefix: list[str] = []
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.fail("running as root: setpriv (util-linux) is needed to drop root's permission override")
        prefix = ["setpriv", "--bounding-set", _OVERRIDES, "--inh-caps", _OVERRIDES]

    def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "PYTHONPATH": str(_SRC), "COLUMNS": "200"}
        env.pop("LOOPGAP_STORE", None)
        return subprocess.run([*prefix, sys.executable, "-m", "loopgap", *args], capture_output=True, text=True,
                              cwd=cwd, env=env, timeout=300, check=False)

    return run
