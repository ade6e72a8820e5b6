"""Logs for the batch-job tests, written by the real simulator: four detector profiles on two short routes,
and a fifth profile's logs to add later (the same seed, so the first four's files are the same bytes)."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from loopgap.config import AppConfig, CorrelateConfig, IngestConfig, MetricsConfig, ReportConfig

MODELS = ("pointpillars@72h", "second@72h", "pvrcnn@72h", "centerpoint@72h")
LATE = "parta2@72h"
#: Few bootstrap resamples, one method, two outcomes, no per-class correlations and a small report (PNG only,
#: 50 dpi, two summary metrics): the job's logic is under test, not the statistics or the figures (tests/pipeline
#: and tests/report check those), and the defaults made each run 25-35 s on a loaded machine.
CORRELATE = CorrelateConfig(n_resamples=100, methods=("pearson",), outcomes=("DS", "collisions"))
REPORT = ReportConfig(figure_dpi=50, figure_formats=("png",), summary_metrics=("NDS", "AP"))
METRICS = MetricsConfig(correlated_classes=())


@pytest.fixture(scope="session")
def sim_logs(simulated_logs: Callable[..., Path]) -> tuple[Path, Path]:
    """``(logs, late)``: the four models' logs (the same study as tests/test_executors.py's), and the fifth
    model's alone; shared, so tests must not write into them."""
    return (simulated_logs(models=",".join(MODELS), routes=2, route_length_m=200, seed=5),
            simulated_logs(models=LATE, routes=2, route_length_m=200, seed=5))


@pytest.fixture
def log_dir(sim_logs: tuple[Path, Path], tmp_path: Path) -> Path:
    """A private copy of the four models' logs (tests add files to it)."""
    return Path(shutil.copytree(sim_logs[0], tmp_path / "incoming"))


def _cfg(log_dir: Path | None, **correlate: Any) -> AppConfig:
    return AppConfig(ingest=IngestConfig(log_dirs=(str(log_dir),) if log_dir else ()),
                     correlate=dataclasses.replace(CORRELATE, **correlate), report=REPORT, metrics=METRICS)


@pytest.fixture(scope="session")
def job_cfg() -> Callable[..., AppConfig]:
    """``job_cfg(log_dir, **correlate)``: the default configuration with ``[ingest] log_dirs = [log_dir]``
    and few bootstrap resamples (``correlate`` overrides ``[correlate]`` keys)."""
    return _cfg


@pytest.fixture(scope="session")
def _done_store(sim_logs: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The four models' logs run through the job once, for tests that start from a finished store."""
    from loopgap.batch.job import run_job

    store = tmp_path_factory.mktemp("batch_done") / "store"
    run_job(store, _cfg(sim_logs[0]))
    return store


@pytest.fixture
def done_store(_done_store: Path, tmp_path: Path) -> Path:
    """A private copy of a store the job has run on once (its logs: ``sim_logs[0]``, which it must not write)."""
    return Path(shutil.copytree(_done_store, tmp_path / "store", symlinks=True))
