"""``loopgap simulate`` end to end on a tiny study (the command module on its own, as the lead registers it)."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from loopgap.cli.simulate import command


def test_simulate_command(tmp_path: Path) -> None:
    out = tmp_path / "runs"
    res = CliRunner().invoke(command, ["--out", str(out), "--models", "perfect,blind", "--routes", "2",
                                       "--route-length", "60", "--jobs", "1"])
    assert res.exit_code == 0, res.output
    assert "mean DS" in res.output and "perfect" in res.output and "blind" in res.output
    assert "4 logs written" in res.output
    assert sorted(p.name for p in (out / "blind").iterdir()) == ["route00_rep0.mcap", "route01_rep0.mcap"]


def test_simulate_command_unknown_model(tmp_path: Path) -> None:
    res = CliRunner().invoke(command, ["--out", str(tmp_path), "--models", "yolo@1h"])
    assert res.exit_code != 0
    assert "unknown model 'yolo@1h'" in str(res.exception)
