"""``loopgap --help`` and every subcommand's ``--help`` explain themselves with an example."""

from __future__ import annotations

import click
import pytest
from click.testing import CliRunner

from loopgap.cli import cli, main


def _commands(group: click.Group, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for name, cmd in sorted(group.commands.items()):
        out.append((*prefix, name))
        if isinstance(cmd, click.Group):
            out.extend(_commands(cmd, (*prefix, name)))
    return out


COMMANDS = _commands(cli)


def test_top_level_help() -> None:
    res = CliRunner().invoke(cli, ["--help"])
    assert res.exit_code == 0
    assert "Example:" in res.output
    for name in cli.commands:
        assert name in res.output


@pytest.mark.parametrize("path", COMMANDS, ids=[" ".join(p) for p in COMMANDS])
def test_subcommand_help_has_an_example(path: tuple[str, ...]) -> None:
    res = CliRunner().invoke(cli, [*path, "--help"])
    assert res.exit_code == 0, res.output
    assert "Example:" in res.output
    assert f"loopgap {' '.join(path)}" in res.output, "the example should show the command itself"
    # A docstring line written at column 0 stops click from dedenting the rest (validate's help was shifted
    # by four spaces, with gaps inside its sentences).
    assert "\n  Example:\n" in res.output, res.output


def test_usage_error_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["no-such-command"]) == 2
    assert main(["validate"]) == 2


def test_the_cli_imports_no_engine_before_a_command_runs() -> None:
    # `loopgap --help` and a scheduled `loopgap recompute` with nothing to do paid 0.7 s at start for modules
    # only `eval` and `ingest` use: their command modules imported the engine at module level.
    import subprocess
    import sys

    code = ("import sys; import loopgap.cli; print(sorted(m for m in ('loopgap.pipeline.eval', 'loopgap.ingest', "
            "'torch', 'matplotlib', 'scipy.stats') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"
