"""``loopgap eval`` on the command line: metrics_summary.json written, piped tables readable, bad input one line."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from loopgap.cli import cli

sys.path.insert(0, str(Path(__file__).resolve().parent / "pipeline"))
pytest.importorskip("pyquaternion")
from test_eval import make_scene  # noqa: E402


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path]:
    gt, det, _ = make_scene(0, n_samples=6)
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "det.json").write_text(json.dumps(det))
    return tmp_path / "gt.json", tmp_path / "det.json"


def test_writes_metrics_summary_and_prints_a_row_per_class(tmp_path: Path, files: tuple[Path, Path]) -> None:
    gt, det = files
    res = CliRunner().invoke(cli, ["eval", "--gt", str(gt), "--det", str(det), "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "o" / "metrics_summary.json").read_text())
    lines = res.output.splitlines()
    for cname in summary["label_aps"]:
        row = next(line for line in lines if line.startswith(f"│ {cname} "))
        # Rounded to 4 significant digits, as every loopgap table.
        assert f"{summary['mean_dist_aps'][cname]:.4g}".rstrip("0") in row, (cname, row)
    assert any(line.startswith("mAP ") and "NDS" in line for line in lines)
    assert lines[-1] == f"wrote {tmp_path / 'o' / 'metrics_summary.json'}"
    assert all(len(line) < 200 for line in lines)


def test_help_has_examples() -> None:
    res = CliRunner().invoke(cli, ["eval", "--help"])
    assert res.exit_code == 0
    assert "Example:" in res.output and "loopgap eval --gt gt.json --det results_nusc.json" in res.output


def test_bad_input_is_one_line_naming_the_file(tmp_path: Path, files: tuple[Path, Path]) -> None:
    gt, _ = files
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    res = CliRunner().invoke(cli, ["eval", "--gt", str(gt), "--det", str(bad), "--out", str(tmp_path)])
    assert res.exit_code == 1
    assert res.output.strip().count("\n") == 0 and res.output.startswith(f"loopgap: error: {bad}: not valid JSON")
    data = json.loads(gt.read_text())
    for boxes in data["results"].values():
        for b in boxes:
            del b["detection_score"]
    unscored = tmp_path / "unscored.json"
    unscored.write_text(json.dumps(data))
    res = CliRunner().invoke(cli, ["eval", "--gt", str(gt), "--det", str(unscored), "--out", str(tmp_path)])
    assert res.exit_code == 1 and f"{unscored}: results[" in res.output and "missing 'detection_score'" in res.output
    res = CliRunner().invoke(cli, ["eval", "--gt", str(gt), "--det", str(gt), "--classes", "unicorn"])
    assert res.exit_code == 1 and "unknown class 'unicorn'" in res.output and res.output.count("\n") == 1
    res = CliRunner().invoke(cli, ["eval", "--gt", str(gt), "--det", str(gt), "--tp-threshold", "3"])
    assert res.exit_code == 2 and "--tp-threshold" in res.output
