"""The catalog in the DuckDB command line (current and previous stable line), and stores that moved.

The CLIs are the ``duckdb-cli`` wheels `make test` installs: the current line's into the venv, the previous
line's into ``.venv/opt/duckdb-cli-1.5`` (see the Makefile).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from loopgap.store import open_store
from loopgap.store.catalog import catalog_moved

_VENV = Path(sys.prefix)
CLIS = {"current": _VENV / "bin" / "duckdb", "previous": _VENV / "opt" / "duckdb-cli-1.5" / "duckdb_cli" / "duckdb"}


def duckdb_cli(which: str, database: Path, sql: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    exe = CLIS[which]
    if not exe.is_file():
        pytest.fail(f"{exe} is missing: `make test` installs the DuckDB CLIs (the dev extras)")
    return subprocess.run([str(exe), "-csv", "-readonly", str(database), "-c", sql], capture_output=True, text=True,
                          timeout=120, check=False, cwd=cwd)


def _version(which: str) -> str:
    exe = CLIS[which]
    if not exe.is_file():
        pytest.fail(f"{exe} is missing: `make test` installs the DuckDB CLIs (the dev extras)")
    return subprocess.run([str(exe), "-version"], capture_output=True, text=True, check=True).stdout


def test_the_two_clis_are_two_stable_lines() -> None:
    # What "previous stable line" means here: 1.5 under a current 2.x (2.0.1 is the duckdb package's pin).
    assert _version("current").startswith("v2."), _version("current")
    assert _version("previous").startswith("v1.5."), _version("previous")


@pytest.mark.parametrize("which", ["current", "previous"])
def test_catalog_opens_in_the_cli_and_reads_what_the_store_holds(which: str, tmp_path: Path,
                                                                  store_kit: SimpleNamespace) -> None:
    root = store_kit.ingested(tmp_path / "store")
    res = duckdb_cli(which, root / "catalog.duckdb",
                     "select model, count(*) as n from detections group by model order by model")
    assert res.returncode == 0, res.stderr
    want = open_store(root).sql("select model, count(*) as n from detections group by model order by model")
    assert res.stdout.splitlines() == ["model,n", *(f"{m},{n}" for m, n in zip(
        want.column("model").to_pylist(), want.column("n").to_pylist(), strict=True))]
    # Every view binds, the store's own (outcome) and the manifest's too.
    for view in ("episodes", "frames", "ground_truth", "tracks", "waypoints", "events", "outcomes", "outcome",
                 "manifest", "episode_metrics", "matches", "model_metrics", "correlations"):
        res = duckdb_cli(which, root / "catalog.duckdb", f"select count(*) as n from {view}")
        assert res.returncode == 0, (view, res.stderr)


def test_copied_store_with_the_original_gone_reads_its_own_files(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    original = store_kit.ingested(tmp_path / "store")
    copy = Path(shutil.copytree(original, tmp_path / "copy"))
    shutil.rmtree(original)
    # loopgap's own queries read the files present, wherever the store is.
    assert open_store(copy).sql("select count(*) as n from episodes").column("n").to_pylist() == [2]
    code, out = store_kit.cli("query", "select count(*) as n from outcome", "--store", str(copy), "--format", "csv")
    assert code == 0 and out.splitlines() == ['"n"', "2"], out
    # The catalog still names the original's place, where nothing is left: DuckDB refuses as it binds the view
    # (before the moved-store check can run), naming the old path.
    res = duckdb_cli("current", copy / "catalog.duckdb", "select count(*) from episodes")
    assert res.returncode != 0 and f"No files found that match the pattern \"{original.resolve()}" in res.stderr
    # `loopgap status` rebuilds it for the new place; then the DuckDB CLI reads the copy.
    assert catalog_moved(copy)
    code, out = store_kit.cli("status", "--store", str(copy))
    assert code == 0, out
    assert not catalog_moved(copy)
    for which in ("current", "previous"):
        res = duckdb_cli(which, copy / "catalog.duckdb", "select count(*) as n from episodes")
        assert res.returncode == 0 and res.stdout.splitlines() == ["n", "2"], res.stderr


def test_copy_never_reads_the_originals_files(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    # Both stores exist and differ: the copy lost an episode. A catalog that read through its absolute paths
    # would count the original's 2; the copy's must refuse, and after a rebuild count its own 1.
    original = store_kit.ingested(tmp_path / "store")
    copy = Path(shutil.copytree(original, tmp_path / "copy"))
    for part in copy.glob("tables/episodes/*/*.parquet"):
        part.unlink()
        break
    res = duckdb_cli("previous", copy / "catalog.duckdb", "select count(*) as n from episodes")
    assert res.returncode != 0 and "moved or been copied" in res.stderr and "loopgap status" in res.stderr, res.stdout
    assert res.stderr.count("\n") <= 2 and not res.stdout  # DuckDB's one line (and its hint line, if any)
    res = duckdb_cli("current", original / "catalog.duckdb", "select count(*) as n from episodes")
    assert res.stdout.splitlines() == ["n", "2"], res.stderr  # the original itself is not affected
    store_kit.cli("status", "--store", str(copy))
    res = duckdb_cli("current", copy / "catalog.duckdb", "select count(*) as n from episodes")
    assert res.returncode == 0 and res.stdout.splitlines() == ["n", "1"], res.stderr


def test_catalog_opened_through_a_relative_path_and_from_the_store_itself(tmp_path: Path,
                                                                         store_kit: SimpleNamespace) -> None:
    root = store_kit.ingested(tmp_path / "store")
    for cwd, db in ((tmp_path, Path("store") / "catalog.duckdb"), (root, Path("catalog.duckdb"))):
        res = duckdb_cli("current", db, "select count(*) as n from outcome", cwd=cwd)
        assert res.returncode == 0 and res.stdout.splitlines() == ["n", "2"], (cwd, res.stderr)


def test_store_readme_is_written_with_the_store(tmp_path: Path, store_kit: SimpleNamespace) -> None:
    from loopgap.store.readme import store_readme
    from loopgap.store.schemas import TABLES

    root = store_kit.ingested(tmp_path / "store")
    text = (root / "README.md").read_text(encoding="utf-8")
    assert text == store_readme()
    for name in TABLES:
        assert f"`{name}`" in text
    for opener in ("pd.read_parquet", "pl.scan_parquet", "duckdb catalog.duckdb", "open_store"):
        assert opener in text
