"""Fixture logs for the ingest tests, written by the shared builder (``make_episode``, tests/conftest.py)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture
def logs_dir(tmp_path: Path, make_episode: Callable[..., Any]) -> tuple[Path, list[Any]]:
    """Three episodes of two models in a nested directory, with what each holds (``Written``)."""
    d = tmp_path / "runs"
    (d / "a").mkdir(parents=True)
    (d / "b" / "deep").mkdir(parents=True)
    written = [
        make_episode(d / "a" / "ep0.mcap", model="pointpillars@80h", route_id=0, seed=1, lidar=True),
        make_episode(d / "a" / "ep1.mcap", model="pointpillars@80h", route_id=1, seed=2),
        make_episode(d / "b" / "deep" / "ep2.mcap", model="centerpoint@36h", route_id=0, seed=3, frames=7),
    ]
    return d, written
