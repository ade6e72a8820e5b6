"""Logs for the batch-job tests, written by the real simulator: four detector profiles on two short routes,
and a fifth profile's logs to add later (the same seed, so the first four's files are the same bytes)."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from loopgap.config import AppConfig, CorrelateConfig, IngestConfig
from loopgap.sim import simulate_study

MODELS = ("pointpillars@72h", "second@72h", "pvrcnn@72h", "centerpoint@72h")
LATE = "parta2@72h"
#: Few bootstrap resamples: the job's logic is under test, not the intervals.
CORRELATE = CorrelateConfig(n_resamples=100)


@pytest.fixture(scope="session")
def sim_logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """``(logs, late)``: the four models' logs, and the fifth model's alone."""
    base = tmp_path_factory.mktemp("batch_logs")
    simulate_study(base / "logs", models=",".join(MODELS), routes=2, route_length_m=200, seed=5, jobs=1)
    simulate_study(base / "late", models=LATE, routes=2, route_length_m=200, seed=5, jobs=1)
    return base / "logs", base / "late"


@pytest.fixture
def log_dir(sim_logs: tuple[Path, Path], tmp_path: Path) -> Path:
    """A private copy of the four models' logs (tests add files to it)."""
    return Path(shutil.copytree(sim_logs[0], tmp_path / "incoming"))


def _cfg(log_dir: Path | None, **correlate: Any) -> AppConfig:
    return AppConfig(ingest=IngestConfig(log_dirs=(str(log_dir),) if log_dir else ()),
                     correlate=dataclasses.replace(CORRELATE, **correlate))


@pytest.fixture(scope="session")
def job_cfg() -> Callable[..., AppConfig]:
    """``job_cfg(log_dir, **correlate)``: the default configuration with ``[ingest] log_dirs = [log_dir]``
    and few bootstrap resamples (``correlate`` overrides ``[correlate]`` keys)."""
    return _cfg
