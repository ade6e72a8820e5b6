"""Fixtures shared by more than one test package."""

from __future__ import annotations

import errno
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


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
