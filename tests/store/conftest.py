"""Real stores for the store tests: small logs of the shared builder (tests/conftest.py), ingested with
``ingest_paths``.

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

import pytest

from loopgap.ingest import ingest_paths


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


def cli(*args: str) -> tuple[int, str]:
    """The CLI in this process (fast); a traceback fails the test instead of becoming output."""
    from click.testing import CliRunner

    from loopgap.cli import cli as group

    res = CliRunner().invoke(group, list(args), terminal_width=200)
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise res.exception
    return res.exit_code, res.output


@pytest.fixture(scope="session")
def store_kit(make_episode: Callable[..., object]) -> SimpleNamespace:
    """The helpers above and two of the shared builder's logs (``make_episode``, tests/conftest.py):

    ``make_logs(d, models=("pp@1", "cp@2"), seed=0)``: one short log per model in ``d`` (created), each
    model with its own driving score; ``ingested(root, models, seed)``: a store of those logs at ``root``
    (the logs beside it, in ``<root>-logs``). Also ``snapshot``, ``loopgap`` (a fresh process) and ``cli``.
    """

    def make_logs(d: Path, models: tuple[str, ...] = ("pp@1", "cp@2"), seed: int = 0) -> Path:
        d.mkdir(parents=True, exist_ok=True)
        for i, model in enumerate(models):
            make_episode(d / f"ep{i}.mcap", model=model, route_id=i, seed=seed + i, frames=12,
                         driving_score=float((seed + i) % 100))
        return d

    def ingested(root: Path, models: tuple[str, ...] = ("pp@1", "cp@2"), seed: int = 0) -> Path:
        logs = make_logs(root.parent / f"{root.name}-logs", models, seed)
        report = ingest_paths([logs], root, jobs=1)
        assert [o.status for o in report.files] == ["ok"] * len(models), report.files
        return root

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
