"""Shared pieces of the fuzz suite and the kill test: simulator logs, their clean store, store checks, totals.

Logs come from the real simulator (``simulate_study``), written once per session; tests damage copies of
their bytes. The size of a run comes from ``LOOPGAP_FUZZ``: unset (or ``ci``) runs a few hundred cases within
``make test``; ``full`` runs thousands (``make fuzz``). Each test adds its figures to :data:`TOTALS`, which is
printed at the end of the session (and written to ``$LOOPGAP_FUZZ_REPORT`` as JSON when that is set).

Helpers are handed to the tests as fixtures (``fuzz_kit``), as ``tests/ingest/conftest.py`` does, because the
project imports test modules by path (``--import-mode=importlib``) and a sibling module cannot be imported.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import orjson
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, Phase, settings

from loopgap.ingest import ingest_paths
from loopgap.store import open_store
from loopgap.store.layout import part_path, table_files
from loopgap.store.manifest import Manifest, ManifestEntry
from loopgap.store.schemas import BASE_TABLES

FULL = os.environ.get("LOOPGAP_FUZZ", "ci").lower() == "full"

# Generation only: a case that breaks a rule is recorded with its recipe and the test fails at the end with
# all of them, so the totals count distinct damaged logs (shrinking would re-run and re-count them).
_COMMON = {"deadline": None, "phases": [Phase.generate], "database": None,
           "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]}
#: ``LOOPGAP_FUZZ_CASES`` overrides the number of damaged logs (to reproduce or to run longer).
_CASES = int(os.environ.get("LOOPGAP_FUZZ_CASES") or 0)
# CI's size: 120 damaged logs (about 0.3-0.6 s each); `make fuzz` runs ten times as many.
settings.register_profile("loopgap-fuzz-ci", max_examples=_CASES or 120, derandomize=True, **_COMMON)
settings.register_profile("loopgap-fuzz-full", max_examples=_CASES or 1200, **_COMMON)
PROFILE = settings.get_profile("loopgap-fuzz-full" if FULL else "loopgap-fuzz-ci")

#: Columns that legitimately differ between two ingests of the same episode from different bytes or runs.
RUN_SPECIFIC = ("ingested_at",)
#: recorded_at is the file's mtime: a rewritten copy of a log has its own (the outcome view orders runs by it).
FILE_SPECIFIC = ("episode_id", "source_id", "source_path", "file_size_bytes", "ingested_at", "recorded_at")
#: Manifest fields that legitimately differ from run to run.
MANIFEST_RUN_SPECIFIC = ("ingested_at",)


@dataclass
class Totals:
    """Figures of one session, by test."""

    by_test: dict[str, Counter[str]] = field(default_factory=dict)

    def add(self, test: str, **counts: int) -> None:
        c = self.by_test.setdefault(test, Counter())
        c.update(counts)


TOTALS = Totals()


def pytest_sessionfinish(session: pytest.Session) -> None:
    """Hand the session's totals to tests/conftest.py, which prints them: through the config, or, in a
    pytest-xdist worker (make test runs two), through the output the controller receives. The controller
    never collects tests/fuzz, so this conftest is not loaded there."""
    if not TOTALS.by_test:
        return
    totals = {"size": "full" if FULL else "ci", "by_test": {t: dict(c) for t, c in TOTALS.by_test.items()}}
    output = getattr(session.config, "workeroutput", None)
    if output is not None:
        output["loopgap_fuzz_totals"] = totals
    else:
        session.config.loopgap_fuzz_totals = totals  # type: ignore[attr-defined]


# --- logs -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GoodLog:
    """A simulator log and its rows in a store that holds nothing else."""

    path: Path
    data: bytes
    source_id: str
    parts: dict[str, bytes]  # table -> the clean part's bytes (episodes without ingested_at, see part_digest)
    rows: dict[str, object]  # table -> pa.Table without FILE_SPECIFIC columns


def simulate(out: Path, *, models: str, routes: int, seed: int, lidar: bool = False, foxglove: bool = False,
             route_length_m: float = 50.0) -> list[Path]:
    """Real simulator logs (the same seed gives the same bytes)."""
    from loopgap.sim import resolve_models, simulate_study

    res = simulate_study(out, models=resolve_models(models, seed), routes=routes, route_length_m=route_length_m,
                         seed=seed, jobs=1, lidar=lidar, foxglove=foxglove)
    return [Path(f) for f in res.files]


def part_digest(path: Path, table: str) -> bytes:
    """A part's bytes, or for ``episodes`` its rows without the run-specific columns (the one difference)."""
    if table != "episodes":
        return path.read_bytes()
    t = pq.read_table(path)
    return orjson.dumps(t.drop_columns([c for c in RUN_SPECIFIC if c in t.column_names]).to_pylist(),
                        option=orjson.OPT_SERIALIZE_NUMPY, default=str)


def entry_rows(root: Path, entry: ManifestEntry, drop: tuple[str, ...] = FILE_SPECIFIC) -> dict[str, object]:
    """An entry's parts as Arrow tables, without the given columns."""
    out = {}
    for table, model in entry.parts:
        t = pq.read_table(part_path(root, table, entry.source_id, {"model": model}))
        out[table] = t.drop_columns([c for c in drop if c in t.column_names])
    return out


@pytest.fixture(scope="session")
def good_logs(tmp_path_factory: pytest.TempPathFactory) -> list[GoodLog]:
    """Four simulator logs (three models, one with LiDAR and Foxglove scenes), each ingested alone once."""
    root = tmp_path_factory.mktemp("fuzz_good")
    paths = simulate(root / "logs", models="3", routes=1, seed=1)
    paths += simulate(root / "logs_lidar", models="voxelrcnn@36h", routes=1, seed=2, lidar=True, foxglove=True)
    out = []
    for i, p in enumerate(sorted(paths)):
        store = root / f"clean{i}"
        rep = ingest_paths([p], store)
        f = rep.files[0]
        assert (f.action, f.status) == ("ingested", "ok"), f
        entry = Manifest(store).entries[f.source_id]
        parts = {t: part_digest(part_path(store, t, f.source_id, {"model": m}), t) for t, m in entry.parts}
        out.append(GoodLog(p, p.read_bytes(), f.source_id, parts, entry_rows(store, entry)))
    return out


# --- store checks ---------------------------------------------------------------------------------------------


def temp_leftovers(root: Path) -> list[Path]:
    """Temporary files anywhere under a store (parts, manifest entries, the catalog and its WAL)."""
    if not root.is_dir():
        return []
    return sorted(p for p in root.rglob("*") if p.name.endswith((".tmp", ".wal")) or ".tmp." in p.name)


def store_problems(root: Path, *, sql: bool = True) -> list[str]:
    """Every way the store's files, manifest and SQL view disagree (empty when consistent).

    Checks: no temporary files; every manifest file parses; every part of a base table is owned by a stored
    (not quarantined) entry that lists it, with the row count the entry recorded; every part an entry lists
    exists; and, through ``Store.sql``, the episodes and row counts are exactly those of the stored entries.
    """
    problems = [f"temporary file left: {p.relative_to(root)}" for p in temp_leftovers(root)]
    manifest = Manifest(root)
    files = sorted(manifest.dir.glob("*.json")) if manifest.dir.is_dir() else []
    if len(files) != len(manifest.entries):
        problems.append(f"{len(files) - len(manifest.entries)} manifest file(s) do not parse")
    stored = {sid: e for sid, e in manifest.entries.items() if e.status != "quarantined"}
    expected_rows = dict.fromkeys(BASE_TABLES, 0)
    for sid, e in stored.items():
        for table, model in e.parts:
            p = part_path(root, table, sid, {"model": model})
            if not p.is_file():
                problems.append(f"{e.path}: manifest lists {table} part {p.name}, which is missing")
            expected_rows[table] += e.rows.get(table, 0)
    for table in BASE_TABLES:
        for p in table_files(root, table):
            e = stored.get(p.stem)
            if e is None:
                problems.append(f"{table} part {p.name} has no stored manifest entry")
                continue
            try:
                n = pq.ParquetFile(p).metadata.num_rows
            except Exception as exc:  # noqa: BLE001 - any failure to read it is the finding
                problems.append(f"{table} part {p.name} does not read: {exc}")
                continue
            if [table, p.parent.name.split("=", 1)[1]] not in [[t, _quote(m)] for t, m in e.parts]:
                problems.append(f"{table} part {p.name} is not listed by its entry")
            if n != e.rows.get(table):
                problems.append(f"{table} part {p.name} holds {n} rows, its entry says {e.rows.get(table)}")
    if sql and (root / "manifest").is_dir():
        store = open_store(root)
        counts = ", ".join(f"(select count(*) from {t}) as {t}" for t in BASE_TABLES)
        got = store.sql(f"select {counts}, (select list(episode_id) from episodes) as ids").to_pylist()[0]
        for t in BASE_TABLES:
            if got[t] != expected_rows[t]:
                problems.append(f"Store.sql sees {got[t]} rows in {t}, the manifest commits {expected_rows[t]}")
        ids = set(got["ids"] or [])
        committed = {sid for sid, e in stored.items() if e.kind == "mcap"}
        if ids != committed:
            problems.append(f"Store.sql sees episodes {sorted(ids ^ committed)[:3]} not matching the manifest")
    return problems


def _quote(model: str) -> str:
    from urllib.parse import quote

    return quote(model, safe="@+-_.,~ ")


def snapshot(root: Path, *, derived: bool = True) -> dict[str, bytes]:
    """A store's content for a byte-for-byte comparison, without what is legitimately run-specific.

    Every file byte for byte (Parquet parts, the matches cache, the recompute state), except: ``episodes``
    parts without ``ingested_at``; manifest entries without ``ingested_at``; the catalog, which is rebuilt
    from the parts (a DuckDB file's bytes are not meant to repeat), with its state file and the lock; and the
    run records (``runs/``: times and pids). The published report counts under ``report/`` whatever hidden
    version folder the symlink names (a random one per publish).
    """
    out: dict[str, bytes] = {}
    report = root / "report"
    if report.is_symlink():
        out |= {f"report/{p.relative_to(report)}": p.read_bytes() for p in sorted(report.rglob("*")) if p.is_file()}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if not p.is_file() or rel in (".lock", ".catalog.json", "catalog.duckdb"):
            continue
        if rel.startswith((".report.", "report/", "runs/")):
            continue
        if rel.startswith("derived") and not derived:
            continue
        if rel.startswith("tables/episodes/") and p.suffix == ".parquet":
            out[rel] = part_digest(p, "episodes")
        elif rel.startswith("manifest/") and p.suffix == ".json":
            d = orjson.loads(p.read_bytes())
            out[rel] = orjson.dumps({k: v for k, v in d.items() if k not in MANIFEST_RUN_SPECIFIC},
                                    option=orjson.OPT_SORT_KEYS)
        else:
            out[rel] = p.read_bytes()
    return out


def snapshot_diff(a: dict[str, bytes], b: dict[str, bytes]) -> list[str]:
    """What differs between two snapshots (file names)."""
    return ([f"only in the first: {k}" for k in sorted(a.keys() - b.keys())]
            + [f"only in the second: {k}" for k in sorted(b.keys() - a.keys())]
            + [f"differs: {k}" for k in sorted(a.keys() & b.keys()) if a[k] != b[k]])


def loopgap_cli(*args: str, timeout: float = 120, **kw: object) -> subprocess.CompletedProcess[str]:
    """``loopgap ARGS`` in a subprocess (the installed entry point, as a user runs it)."""
    exe = Path(sys.executable).with_name("loopgap")
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "loopgap"]
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout, env=env,
                          check=False, **kw)  # type: ignore[call-overload]


@pytest.fixture(scope="session")
def fuzz_kit() -> SimpleNamespace:
    """The helpers above, for the test modules."""
    return SimpleNamespace(FULL=FULL, PROFILE=PROFILE, TOTALS=TOTALS, FILE_SPECIFIC=FILE_SPECIFIC,
                           store_problems=store_problems, snapshot=snapshot, snapshot_diff=snapshot_diff,
                           part_digest=part_digest, entry_rows=entry_rows, temp_leftovers=temp_leftovers,
                           simulate=simulate, loopgap_cli=loopgap_cli, rmtree=shutil.rmtree)
