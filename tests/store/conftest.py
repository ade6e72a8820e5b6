"""Real stores for the store tests: small logs written with EpisodeWriter, ingested with ``ingest_paths``.

Helpers are fixtures, since the project imports test modules by path (``--import-mode=importlib``).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from loopgap.ingest import ingest_paths
from loopgap.logs import EpisodeMeta, EpisodeWriter


def write_log(path: Path, model: str, route_id: int, seed: int, frames: int = 12) -> None:
    """A short deterministic episode with a few boxes per frame and an outcome."""
    rng = np.random.default_rng(seed)
    meta = EpisodeMeta(model=model, route_id=route_id, town="Town01", repetition=0, hz=10.0,
                       detector=model.split("@")[0], seed=seed)
    with EpisodeWriter(path, meta) as w:
        w.write_route(0, route_id=route_id, town="Town01", x_m=[0.0, 100.0], y_m=[0.0, 0.0],
                      target_speed_mps=[8.0, 8.0])
        for k in range(frames):
            w.write_ego(k, x_m=0.8 * k, y_m=0.0, yaw_rad=0.0, speed_mps=8.0)
            n = 3
            boxes = np.column_stack([rng.uniform(-30, 30, (n, 3)), rng.uniform(1, 4, (n, 3)), rng.uniform(-3, 3, n)])
            w.write_ground_truth(k, ids=np.arange(n), classes=rng.integers(0, 2, n), boxes=boxes,
                                 velocities=rng.normal(size=(n, 2)))
            w.write_detections(k, classes=rng.integers(0, 2, n), boxes=boxes + 0.1, scores=rng.uniform(0, 1, n),
                               velocities=rng.normal(size=(n, 2)))
            w.write_tracks(k, track_ids=np.arange(2), classes=["car"] * 2, boxes=boxes[:2],
                           velocities=np.zeros((2, 2)), ages=[k] * 2, hits=[4] * 2)
            w.write_waypoints(k, np.column_stack([np.arange(1, 5) * 2.0, np.zeros(4)]))
            w.write_waypoints(k, np.column_stack([np.arange(1, 5) * 2.0, np.zeros(4)]), given="ground_truth")
        w.write_outcome(frames - 1, status="Completed", driving_score=float(seed % 100), route_completion=100.0,
                        infraction_penalty=0.5, route_length_m=100.0, duration_s=frames / 10)


def make_logs(d: Path, models: tuple[str, ...] = ("pp@1", "cp@2"), seed: int = 0) -> Path:
    """One log per model in ``d`` (created)."""
    d.mkdir(parents=True, exist_ok=True)
    for i, model in enumerate(models):
        write_log(d / f"ep{i}.mcap", model, route_id=i, seed=seed + i)
    return d


def snapshot(root: Path) -> dict[str, str]:
    """Every file under ``root`` with the SHA-256 of its bytes: a store that changed in any way differs."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def loopgap(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None,
            ) -> subprocess.CompletedProcess[str]:
    """The real CLI in a fresh process (tracebacks and exit codes exactly as a user sees them)."""
    full_env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "src"), **(env or {})}
    full_env.pop("LOOPGAP_STORE", None)
    return subprocess.run([sys.executable, "-m", "loopgap", *args], capture_output=True, text=True, cwd=cwd,
                          env=full_env, timeout=300, check=False)


def ingested(root: Path, models: tuple[str, ...] = ("pp@1", "cp@2"), seed: int = 0) -> Path:
    """A store of one episode per model at ``root`` (its logs beside it, in ``<root>-logs``)."""
    logs = make_logs(root.parent / f"{root.name}-logs", models, seed)
    report = ingest_paths([logs], root, jobs=1)
    assert [o.status for o in report.files] == ["ok"] * len(models), report.files
    return root


def cli(*args: str) -> tuple[int, str]:
    """The CLI in this process (fast); a traceback fails the test instead of becoming output."""
    from click.testing import CliRunner

    from loopgap.cli import cli as group

    res = CliRunner().invoke(group, list(args), terminal_width=200)
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise res.exception
    return res.exit_code, res.output


@pytest.fixture(scope="session")
def store_kit() -> SimpleNamespace:
    """The helpers above: ``ingested``, ``snapshot``, ``loopgap`` (a fresh process), ``cli``, ``make_logs``."""
    return SimpleNamespace(ingested=ingested, snapshot=snapshot, loopgap=loopgap, cli=cli, make_logs=make_logs)


@pytest.fixture
def as_reader(unprivileged_cli: Callable[..., subprocess.CompletedProcess[str]],
              ) -> Iterator[Callable[..., subprocess.CompletedProcess[str]]]:
    """Run the CLI on a store made read-only (chmod a-w) by a user who cannot write it (as root: without the
    capabilities that ignore permission bits, see ``unprivileged_cli``)."""
    made: list[Path] = []

    def run(*args: str, store: Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
        for p in [*store.rglob("*"), store]:
            p.chmod(0o555 if p.is_dir() else 0o444)
        made.append(store)
        return unprivileged_cli(*args, cwd=cwd)

    yield run
    for store in made:
        for p in [store, *store.rglob("*")]:
            p.chmod(0o755 if p.is_dir() else 0o644)
