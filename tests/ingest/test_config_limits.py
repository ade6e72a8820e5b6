"""The ``[ingest]`` chunk limits of ``loopgap.toml`` reach the reader, in ``loopgap ingest`` and ``validate``.

Regression (issue 11 follow-up of defect 9): ``_process`` opened every log with the default limits, so a
smaller ``max_chunk_uncompressed_mb`` in ``loopgap.toml`` was accepted by ``config show`` and then ignored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.cli import ingest as ingest_cmd
from loopgap.cli import validate as validate_cmd

for _cmd in (ingest_cmd.command, validate_cmd.command):
    if _cmd.name not in cli.commands:
        cli.add_command(_cmd)


@pytest.fixture
def lidar_log(tmp_path: Path, make_episode: Any) -> Path:
    """A log whose LiDAR chunks hold about 4 MiB uncompressed (12 frames of 20,000 points)."""
    d = tmp_path / "runs"
    d.mkdir()
    make_episode(d / "ep.mcap", frames=12, lidar=True, points=20_000)
    return d


@pytest.mark.parametrize("jobs", [1, 2])
def test_small_max_chunk_uncompressed_mb_quarantines_what_the_default_accepts(tmp_path: Path, lidar_log: Path,
                                                                              jobs: int) -> None:
    runner = CliRunner()
    ok = runner.invoke(cli, ["ingest", str(lidar_log), "--store", str(tmp_path / "default"), "--jobs", str(jobs)])
    assert ok.exit_code == 0, ok.output
    toml = tmp_path / "loopgap.toml"
    toml.write_text("[ingest]\nmax_chunk_uncompressed_mb = 1\n")
    res = runner.invoke(cli, ["--config", str(toml), "ingest", str(lidar_log), "--store", str(tmp_path / "small"),
                              "--jobs", str(jobs)])
    assert res.exit_code == 3, res.output
    (line,) = [ln for ln in res.output.splitlines() if ln.startswith("quarantined")]
    assert str(lidar_log / "ep.mcap") in line and "max_chunk_uncompressed_mb" in line
    assert "declares" in line and "(1048576 bytes" in line


def test_validate_reads_the_same_limits(tmp_path: Path, lidar_log: Path) -> None:
    runner = CliRunner()
    ok = runner.invoke(cli, ["validate", str(lidar_log)])
    assert ok.exit_code == 0, ok.output
    toml = tmp_path / "loopgap.toml"
    toml.write_text("[ingest]\nmax_chunk_uncompressed_mb = 1\n")
    res = runner.invoke(cli, ["--config", str(toml), "validate", str(lidar_log)])
    assert res.exit_code == 1, res.output
    assert "max_chunk_uncompressed_mb" in res.output
