"""Piped output stays readable (issue 13): run as a user pipes it (`| cat`, `> file`, no COLUMNS), no table
cell is cut to "…", floats are rounded in tables (csv keeps them exact), and no line ends in blanks.

The commands run in a fresh process with stdout a pipe, since what rich does depends on whether the real
stdout is a terminal. The store is a reduced demo study (3 models x 2 routes of 60 m) under a long path, so
that its title is wider than rich's 80-column default for a pipe.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from loopgap.config import AppConfig, CorrelateConfig, ReportConfig
from loopgap.demo import run_demo
from loopgap.store.schemas import TABLES, describe

#: A demo study and a report in a fresh process: about 15 s here.
pytestmark = pytest.mark.slow

_SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("piped") / ("a-long-directory-name-" * 5)
    with warnings.catch_warnings():
        # Short routes: every model may complete them all, making some correlations undefined.
        warnings.simplefilter("ignore")
        run_demo(out, AppConfig(correlate=CorrelateConfig(n_resamples=100),
                                report=ReportConfig(figure_formats=("png",), figure_dpi=50)), jobs=1,
                 sizes={"models": ["perfect", "poor", "pointpillars@36h"], "routes": 2, "route_length_m": 60.0})
    return out / "store"


def _piped(*args: str) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES", "LOOPGAP_STORE")}
    env["PYTHONPATH"] = str(_SRC)
    # capture_output: stdout (and stderr) are pipes, as under `| cat`.
    res = subprocess.run([sys.executable, "-m", "loopgap", *args], capture_output=True, text=True, env=env,
                         timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines, res.stderr
    assert not any("…" in line for line in lines), [line for line in lines if "…" in line]
    assert all(line == line.rstrip() for line in lines), [line for line in lines if line != line.rstrip()]
    return lines


def test_query_piped_rounds_floats_and_keeps_long_text_whole(store: Path) -> None:
    # Regression: piped, the table was cut at 80 columns ("met…", "0.7179…") and floats were never rounded.
    lines = _piped("query", "select 0.717912345 as x, repeat('m', 200) as metric, 96.7::double as ds, "
                   "1234567.0::double as n, 0.000123::double as small, 'nan'::double as bad, null as missing",
                   "--store", str(store))
    row = next(line for line in lines if "mmm" in line)
    cells = [c.strip() for c in row.strip("│").split("│")]
    assert cells == ["0.7179", "m" * 200, "96.7", "1234567", "0.000123", "NaN", ""]
    assert lines[-1] == "1 row"


def test_query_csv_stays_exact(store: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(_SRC)}
    res = subprocess.run([sys.executable, "-m", "loopgap", "query", "select 0.717912345::double as x", "--store",
                          str(store), "--format", "csv"], capture_output=True, text=True, env=env, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[1:] == ["0.717912345"]


def test_status_piped_keeps_the_store_path_whole(store: Path) -> None:
    lines = _piped("status", "--store", str(store))
    assert lines[0] == f"store {store}"
    assert any(line.startswith("│ detections ") for line in lines)


def test_schema_piped_keeps_every_description_whole() -> None:
    lines = _piped("schema")
    text = "\n".join(lines)
    for name in TABLES:
        for col in describe(name):
            if col["doc"]:
                assert col["doc"] in text, (name, col["column"])


def test_report_piped_prints_table1_whole(store: Path, tmp_path: Path) -> None:
    # Few resamples and one small figure format: the piped text is the test (the defaults took 25 s here).
    toml = tmp_path / "loopgap.toml"
    toml.write_text("[correlate]\nn_resamples = 100\n[report]\nfigure_formats = ['png']\nfigure_dpi = 50\n")
    lines = _piped("--config", str(toml), "report", "--store", str(store), "--out", str(tmp_path / "report"))
    head = next(i for i, line in enumerate(lines) if line.startswith("Table 1"))
    table = lines[head + 1:]
    assert any("nuScenes Detection Score (NDS)" in line for line in table)
    assert any(line.startswith("Absolute values of Pearson's r over 3 models") for line in table), \
        "the caption is one line, not folded at 80 columns"
