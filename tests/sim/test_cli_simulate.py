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
    # A name that is neither a study model nor a profile is a usage error naming --models (exit 2, issue 13).
    res = CliRunner().invoke(command, ["--out", str(tmp_path), "--models", "yolo@1h"])
    assert res.exit_code == 2
    assert "--models" in res.output and "yolo@1h" in res.output, res.output


def test_summary_keeps_sampled_names_whole_in_a_piped_terminal(tmp_path: Path) -> None:
    # Regression: piped output is 80 columns wide and cut every sampled name to "prior-…", which made the
    # sampled profiles (prior-s3-000, prior-s3-001, ...) indistinguishable.
    from rich.console import Console

    from loopgap.sim import resolve_models, simulate_study, summary_table

    names = resolve_models(18, seed=3)
    res = simulate_study(tmp_path, models=names, routes=1, route_length_m=50.0, seed=3, jobs=1)
    console = Console(width=80, record=True)
    console.print(summary_table(res))
    text = console.export_text()
    assert all(n in text for n in names)
