"""Usage errors (issue 13): a bad option value, a missing path or an unknown option is one line on stderr that
names the option, and exits 2, before any work starts (no worker, no store, no output directory)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from loopgap.cli import cli, main
from loopgap.cli import simulate as simulate_cli


def _usage_error(args: list[str]) -> str:
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2, res.output
    assert res.stdout == "", "a usage error prints nothing on stdout"
    lines = res.stderr.splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("loopgap: error: "), lines[0]
    return lines[0]


# (arguments after `simulate --out OUT`, the option named, a phrase of the problem)
SIMULATE = [
    (["--routes", "0"], "'--routes'", "0 is not in the range x>=1"),
    (["--routes", "-3"], "'--routes'", "-3 is not in the range x>=1"),
    (["--hz", "0"], "'--hz'", "0.0 is not in the range 1.0<=x<=100.0"),
    (["--hz", "101"], "'--hz'", "101.0 is not in the range 1.0<=x<=100.0"),
    (["--hz", "nan"], "'--hz'", "'nan' is not a finite number"),
    (["--route-length", "0"], "'--route-length'", "0.0 is not in the range x>=50"),
    (["--route-length", "-100"], "'--route-length'", "-100.0 is not in the range x>=50"),
    (["--route-length", "inf"], "'--route-length'", "'inf' is not a finite number"),
    (["--repetitions", "0"], "'--repetitions'", "0 is not in the range x>=1"),
    (["--seed", "-1"], "'--seed'", "-1 is not in the range x>=0"),  # was a ValueError traceback from a worker
    (["--jobs", "-1"], "'--jobs'", "-1 is not in the range x>=0"),
    (["--models", "0"], "'--models'", "a count must be in 1..100000, got 0"),
    (["--models", "-1"], "'--models'", "a count must be in 1..100000, got -1"),  # was "unknown model '-1'"
    (["--models", "100001"], "'--models'", "a count must be in 1..100000, got 100001"),
    (["--models", "pointpilars@36h"], "'--models'", "unknown model 'pointpilars@36h' (known: pointpillars@36h"),
    (["--models", ","], "'--models'", "no model named"),
    (["--routes", "x"], "'--routes'", "'x' is not a valid integer"),
]


@pytest.mark.parametrize(("args", "option", "problem"), SIMULATE)
def test_simulate_bad_values_are_usage_errors(tmp_path: Path, args: list[str], option: str, problem: str) -> None:
    out = tmp_path / "runs"
    line = _usage_error(["simulate", "--out", str(out), *args])
    assert line.startswith(f"loopgap: error: simulate: Invalid value for {option}"), line
    assert problem in line, line
    assert line.endswith("(see 'loopgap simulate -h')")
    assert not out.exists(), "nothing was simulated"


@pytest.mark.parametrize("command", [["simulate", "--out", "runs"], ["ingest", "."], ["recompute"], ["demo"]])
def test_negative_jobs_is_a_usage_error_in_every_command(command: list[str]) -> None:
    for flag in ("--jobs", "-j"):
        line = _usage_error([*command, flag, "-1"])
        assert f"{command[0]}: Invalid value for '--jobs' / '-j': -1 is not in the range x>=0" in line, line


def test_every_jobs_option_refuses_negative_counts() -> None:
    # The audit, kept: a new command with --jobs gets the same type, or this fails.
    def walk(group: Any) -> list[Any]:
        subs = getattr(group, "commands", {})
        return [group, *(c for sub in subs.values() for c in walk(sub))]

    jobs = [(cmd.name, p) for cmd in walk(cli) for p in cmd.params if p.name == "jobs"]
    assert {name for name, _ in jobs} >= {"simulate", "ingest", "recompute", "demo"}
    for name, param in jobs:
        assert getattr(param.type, "min", None) == 0, name


def test_ingest_of_a_missing_path_is_a_usage_error(tmp_path: Path) -> None:
    # Regression: `ingest /nonexistent` counted as "quarantined 1", created the store and exited 3.
    store = tmp_path / "store"
    missing = tmp_path / "nonexistent"
    line = _usage_error(["ingest", str(missing), "--store", str(store)])
    assert line == (f"loopgap: error: ingest: Invalid value for 'PATHS...': Path '{missing}' does not exist "
                    "(see 'loopgap ingest -h')")
    assert not store.exists(), "the store was not touched"


def test_ingest_names_the_missing_one_of_several_paths(tmp_path: Path) -> None:
    (tmp_path / "logs").mkdir()
    line = _usage_error(["ingest", str(tmp_path / "logs"), str(tmp_path / "gone.mcap"), "--store",
                         str(tmp_path / "s")])
    assert f"Path '{tmp_path / 'gone.mcap'}' does not exist" in line


@pytest.mark.parametrize(("args", "expected"), [
    (["status", "--bogus"], "loopgap: error: status: No such option '--bogus' (see 'loopgap status -h')"),
    (["no-such-command"], "loopgap: error: No such command 'no-such-command' (see 'loopgap -h')"),
    (["config", "show", "--x"], "loopgap: error: config show: No such option '--x' (see 'loopgap config show -h')"),
    (["validate"], "loopgap: error: validate: Missing argument 'PATHS...' (see 'loopgap validate -h')"),
])
def test_unknown_options_and_missing_arguments_are_one_line(args: list[str], expected: str) -> None:
    assert _usage_error(args) == expected


def test_console_script_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--out", "x", "--routes", "0"]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_a_group_alone_still_prints_its_help() -> None:
    # click signals "no subcommand" with a UsageError subclass; it must stay the help, not become one line.
    res = CliRunner().invoke(cli, ["config"])
    assert res.output.startswith("Usage: ") and "config [OPTIONS] COMMAND" in res.output and "show" in res.output


def test_cli_bounds_are_the_simulators() -> None:
    # The CLI checks simulate's bounds before any worker starts; simulate_study enforces the same ones for
    # library callers. Just outside each CLI bound the library refuses too, so the two cannot drift apart.
    from loopgap.errors import SimError
    from loopgap.sim import resolve_models, simulate_study

    eps = 1e-6
    for kw in ({"routes": 0}, {"repetitions": 0}, {"route_length_m": simulate_cli.MIN_ROUTE_LENGTH_M - eps},
               {"hz": simulate_cli.MIN_HZ - eps}, {"hz": simulate_cli.MAX_HZ + eps}):
        with pytest.raises(SimError):
            simulate_study("/nonexistent-out", models=["perfect"], **kw)
    with pytest.raises(SimError, match="count"):
        resolve_models(simulate_cli.MAX_MODEL_COUNT + 1)
    assert len(resolve_models(simulate_cli.MAX_MODEL_COUNT, 0)) == simulate_cli.MAX_MODEL_COUNT


def test_a_count_above_16_samples_the_prior_and_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # --models 99 is valid: 99 profiles drawn from the prior, without the 16 study models. The command says so
    # before the (long) run, since "99" reads easily as "the 16 and more".
    import loopgap.sim

    seen: dict[str, Any] = {}

    def fake_study(out_dir: str, **kw: Any) -> Any:
        seen.update(kw)
        return type("Result", (), {"files": (), "out_dir": Path(out_dir)})()

    monkeypatch.setattr(loopgap.sim, "simulate_study", fake_study)
    monkeypatch.setattr(loopgap.sim, "summary_table", lambda _result: "")
    res = CliRunner().invoke(cli, ["simulate", "--out", str(tmp_path), "--models", "99", "--seed", "3"])
    assert res.exit_code == 0, res.output
    names = seen["models"]
    assert len(names) == 99 and all(re.fullmatch(r"prior-s3-\d{3}", n) for n in names)
    assert res.stdout.splitlines()[0] == ("99 detector profiles sampled from the prior with seed 3 "
                                          "(prior-s3-000 .. prior-s3-098); the study's own models are --models 16")
    few = CliRunner().invoke(cli, ["simulate", "--out", str(tmp_path), "--models", "4"])
    assert few.exit_code == 0 and "sampled" not in few.output
    assert len(seen["models"]) == 4 and not seen["models"][0].startswith("prior-")
