"""``loopgap validate``'s text output (issue 13): one line per error and per warning, each naming its file."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from click.testing import CliRunner

from loopgap.cli import cli


def test_every_error_and_warning_line_names_its_file(tmp_path: Path, make_episode: Callable[..., Any]) -> None:
    # Regression: errors were indented lines under the file's header ("      error: ..."), so `grep error:` (or
    # an editor's error list) lost which file each one was about.
    good = tmp_path / "good.mcap"
    make_episode(good)
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    truncated = tmp_path / "[cut].mcap"  # brackets: a path is text, never rich markup
    truncated.write_bytes(good.read_bytes()[:3000])
    res = CliRunner().invoke(cli, ["validate", str(good), str(garbage), str(truncated)])
    assert res.exit_code == 1, res.output
    lines = res.output.splitlines()
    assert any(line.startswith(f"ok    {good} (pointpillars@80h, RouteScenario_3): 20 frames, ") for line in lines), \
        lines
    i = lines.index(f"FAIL  {garbage}: 0 frames, 0 messages")
    assert lines[i + 1] == f"{garbage}: error: not an MCAP file (bad magic bytes)"
    cut = [line for line in lines if line.startswith(f"{truncated}: ")]
    assert any(line.startswith(f"{truncated}: error: truncated file") for line in cut), lines
    assert any(line.startswith(f"{truncated}: error: missing required topic") for line in cut), lines
    assert any(line.startswith(f"{truncated}: warning: optional topic") for line in cut), lines
    details = [line for line in lines if ": error: " in line or ": warning: " in line]
    assert details and all(line.startswith((f"{garbage}: ", f"{truncated}: ")) for line in details)
    assert lines[-1] == "1 of 3 files valid"


def test_quiet_leaves_out_the_valid_files(tmp_path: Path, make_episode: Callable[..., Any]) -> None:
    make_episode(tmp_path / "good.mcap")
    (tmp_path / "bad.mcap").write_bytes(b"nope")
    res = CliRunner().invoke(cli, ["validate", "-q", str(tmp_path)])
    assert res.output.splitlines() == [f"FAIL  {tmp_path / 'bad.mcap'}: 0 frames, 0 messages",
                                       f"{tmp_path / 'bad.mcap'}: error: not an MCAP file (bad magic bytes)",
                                       "1 of 2 files valid"]
