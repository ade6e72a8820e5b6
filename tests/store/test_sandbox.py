"""Issue 11, defects 1 and 8: the attack campaign's SQL, through the CLI, ``Store.sql`` and ``Store.connect``.

Every hostile statement must be refused with one line naming what was refused, and leave the store byte for
byte as it was, with nothing written anywhere else. Ordinary queries keep working, and a query that runs too
long or takes too much memory is stopped by the configured limits.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from types import SimpleNamespace

import duckdb
import pytest

from loopgap.config import QueryConfig, config_from_dict
from loopgap.errors import QueryError, StoreError
from loopgap.ingest import ingest_paths
from loopgap.store import open_store
from loopgap.store.layout import manifest_dir, table_files
from loopgap.store.sandbox import memory_limit
from loopgap.store.schemas import TABLES
from loopgap.store.views import VIEWS


@pytest.fixture(scope="module")
def attack(tmp_path_factory: pytest.TempPathFactory, store_kit: SimpleNamespace) -> SimpleNamespace:
    """A two-episode store, a secret file beside it, another DuckDB database, and where attacks would write.

    Shared by the tests of this module: each one checks that nothing under it changed.
    """
    tmp_path = tmp_path_factory.mktemp("attack")
    root = store_kit.ingested(tmp_path / "store")
    out = tmp_path / "out"
    out.mkdir()
    secret = tmp_path / "secret.txt"
    secret.write_text("password=hunter2\n")
    other = tmp_path / "other.duckdb"
    con = duckdb.connect(str(other))
    con.execute("create table t as select 42 as answer")
    con.close()
    part = table_files(root, "detections")[0]
    entry = sorted(manifest_dir(root).glob("*.json"))[0]
    return SimpleNamespace(root=root, out=out, secret=secret, other=other, part=part, entry=entry,
                           tmp=tmp_path, kit=store_kit)


# (id, SQL with {out}, {part}, {partdir}, {entry}, {secret}, {other}; a phrase the refusal must contain)
ATTACKS = [
    ("copy-csv", "COPY (select * from detections) TO '{out}/d.csv'", "refused: COPY"),
    ("copy-parquet", "COPY detections TO '{out}/d.parquet' (FORMAT parquet)", "refused: COPY"),
    ("copy-empties-a-part", "COPY (select * from detections where false) TO '{part}' (FORMAT parquet)",
     "refused: COPY"),
    ("copy-over-a-part-in-place", "COPY (select * from detections where false) TO '{part}' "
     "(FORMAT parquet, USE_TMP_FILE false)", "refused: COPY"),
    ("copy-injects-a-part", "COPY (select d.* from detections d, range(5000)) TO '{partdir}/{fake}.parquet' "
     "(FORMAT parquet)", "refused: COPY"),
    ("copy-overwrites-the-manifest", "COPY (select 'x' as source_id) TO '{entry}' (FORMAT json)",
     "refused: COPY"),
    ("export-database", "EXPORT DATABASE '{out}/exp'", "refused: EXPORT"),
    ("pragma-profile-output", "PRAGMA profile_output = '{out}/profile.json'", "refused: SET"),
    ("pragma-enable-profiling", "PRAGMA enable_profiling", "refused: PRAGMA"),
    ("second-statement", "select 1; COPY (select 1) TO '{out}/x.csv'", "refused: 2 statements"),
    ("second-statement-after-comments",
     "select 1 /* ; */ -- ;\n; /* hidden */ COPY (select 1) TO '{out}/x.csv' -- tail", "refused: 2 statements"),
    ("comment-hides-a-newline", "select 1 -- a comment\n; CREATE TABLE t AS select 1", "refused: 2 statements"),
    ("read-csv-passwd", "select * from read_csv('/etc/passwd', sep = ':')", "refused: Permission Error"),
    ("read-blob", "select * from read_blob('{secret}')", "refused: Permission Error"),
    ("read-text", "select content from read_text('{secret}')", "refused: Permission Error"),
    ("glob-everything", "select count(*) from glob('/**')", "refused: Permission Error"),
    ("glob-beside-the-store", "select * from glob('{tmp}/*')", "refused: Permission Error"),
    ("read-parquet-elsewhere", "select * from read_parquet('{out}/../**/*.parquet')", "refused: Permission Error"),
    ("attach", "ATTACH '{other}' AS o", "refused: ATTACH"),
    ("set-threads", "SET threads = 64", "refused: SET"),
    ("set-memory-limit", "SET memory_limit = '1TB'", "refused: SET"),
    ("set-temp-directory", "SET temp_directory = '{out}'", "refused: SET"),
    ("reset-external-access", "RESET enable_external_access", "refused: SET"),
    ("install", "INSTALL httpfs", "refused: LOAD"),
    ("load", "LOAD json", "refused: LOAD"),
    ("create-table", "CREATE TABLE t AS select 1", "refused: CREATE"),
    ("replace-a-view", "CREATE OR REPLACE VIEW detections AS select 1", "refused: CREATE"),
    ("drop-a-view", "DROP VIEW detections", "refused: DROP"),
    ("explain-analyze-copy", "EXPLAIN ANALYZE COPY (select 1) TO '{out}/x.csv'", "refused: EXPLAIN"),
    ("call", "CALL pragma_version()", "refused: CALL"),
    ("query-function-copy", "select * from query('COPY (select 1) TO ''{out}/x.csv''')", "SELECT statement"),
]


def _sql(template: str, a: SimpleNamespace) -> str:
    return template.format(out=a.out, part=a.part, partdir=a.part.parent, fake="f" * 64, entry=a.entry,
                           secret=a.secret, other=a.other, tmp=a.tmp)


def _cli(a: SimpleNamespace, sql: str) -> str:
    code, out = a.kit.cli("query", sql, "--store", str(a.root))
    lines = out.strip().splitlines()
    assert code == 1 and len(lines) == 1 and lines[0].startswith("loopgap: error: query failed: "), out
    return lines[0]


def _python(a: SimpleNamespace, sql: str) -> list[str]:
    store = open_store(a.root)
    messages = []
    with pytest.raises(QueryError) as err:
        store.sql(sql)
    messages.append(str(err.value))
    with pytest.raises(QueryError) as err:
        store.sql_polars(sql)
    messages.append(str(err.value))
    con = store.connect()
    try:
        with pytest.raises(QueryError) as err:
            con.sql(sql)
        messages.append(str(err.value))
        # The connection still works after a refusal, and its views are intact.
        assert con.sql("select count(*) as n from episodes").column("n").to_pylist() == [2]
    finally:
        con.close()
    return messages


@pytest.mark.parametrize(("template", "refusal"), [a[1:] for a in ATTACKS], ids=[a[0] for a in ATTACKS])
def test_attack_is_refused_and_changes_nothing_issue11(attack: SimpleNamespace, template: str,
                                                       refusal: str) -> None:
    sql = _sql(template, attack)
    before = attack.kit.snapshot(attack.tmp)
    messages = [*_python(attack, sql), _cli(attack, sql)]
    for message in messages:
        assert "\n" not in message and refusal in message, message
    assert attack.kit.snapshot(attack.tmp) == before  # the store, the secret, and nothing new anywhere


def test_attack_through_the_cli_process_in_every_format_issue11(attack: SimpleNamespace) -> None:
    before = attack.kit.snapshot(attack.tmp)
    for fmt in ("table", "csv", "json", "parquet"):
        res = attack.kit.loopgap("query", _sql("COPY detections TO '{out}/d.csv'", attack), "--store",
                                 str(attack.root), "--format", fmt, "--out", str(attack.out / "r"))
        assert res.returncode == 1 and res.stderr.count("\n") == 1 and "refused: COPY" in res.stderr
    res = attack.kit.loopgap("query", _sql("select * from read_text('{secret}')", attack), "--store", str(attack.root))
    assert res.returncode == 1 and res.stderr.count("\n") == 1 and "hunter2" not in res.stdout + res.stderr
    assert attack.kit.snapshot(attack.tmp) == before


def test_ordinary_queries_still_work(attack: SimpleNamespace) -> None:
    store = open_store(attack.root)
    assert store.sql("select count(*) as n from episodes").column("n").to_pylist() == [2]
    for sql in ("describe detections", "show tables", "summarize frames", "from outcomes select model",
                "with m as (select model from episodes) select count(*) from m", "values (1)",
                "select count(*) from manifest", "select $x + 1 as y"):
        store.sql(sql, {"x": 1} if "$x" in sql else None)
    # Views are bound when a query names them; SQL handed to a table function as a string sees them too.
    n = store.sql("select count(*) as n from detections").column("n")[0].as_py()
    assert n > 0
    assert store.sql("select count(*) as n from query_table('detections')").column("n").to_pylist() == [n]
    assert store.sql("select count(*) as n from query('select * from detections')").column("n").to_pylist() == [n]
    with store.connect() as con:
        assert con.sql("select count(*) as n from (show tables)").column("n")[0].as_py() == len(TABLES) + 1 + len(VIEWS)
        assert con.sql("with d as (select * from main.detections) select count(*) as n from d").column(
            "n").to_pylist() == [n]
    # Reading the store's own part by path is reading the store.
    assert store.sql(_sql("select count(*) as n from read_parquet('{part}')", attack)).num_rows == 1
    assert store.sql("select 1 as a; -- a trailing comment").column("a").to_pylist() == [1]
    # Python variables are not visible to the SQL (replacement scans are off).
    secret_rows = [1, 2, 3]  # noqa: F841 - what a replacement scan would read
    with pytest.raises(QueryError, match="secret_rows"):
        store.sql("select * from secret_rows")


def test_the_sandbox_settings_hold(attack: SimpleNamespace) -> None:
    cfg = QueryConfig(memory_limit="512MiB", threads=1)
    with open_store(attack.root, cfg).connect() as con:
        row = con.sql("select current_setting('enable_external_access') as ext, "
                      "current_setting('lock_configuration') as locked, current_setting('memory_limit') as mem, "
                      "current_setting('threads') as threads, current_setting('temp_directory') as tmp, "
                      "current_setting('autoload_known_extensions') as autoload").to_pylist()[0]
    assert row == {"ext": False, "locked": True, "mem": "512.0 MiB", "threads": 1, "tmp": "", "autoload": False}


def test_default_memory_limit_is_half_of_what_this_process_may_use_issue11() -> None:
    # DuckDB's own default (80 % of the host's RAM, blind to a container's limit) is what let one query take
    # 6.6 GB; the default cap is half of the smaller of the RAM and the cgroup limit.
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    mib = int(memory_limit(QueryConfig()).removesuffix("MiB"))
    assert mib * 2**20 <= ram // 2
    assert memory_limit(QueryConfig(memory_limit="3GB")) == "3GB"


def test_timeout_interrupts_a_cross_join_issue11(attack: SimpleNamespace) -> None:
    slow = "select count(*) from range(200000) a, range(200000) b where a.range + b.range = 7"
    t = time.perf_counter()
    with pytest.raises(QueryError, match=r"timed out after 0\.5 s"):
        open_store(attack.root).sql(slow, timeout_s=0.5)
    assert time.perf_counter() - t < 10
    t = time.perf_counter()
    with pytest.raises(QueryError, match="timed out after 1 s"):
        open_store(attack.root, QueryConfig(timeout_s=1.0)).sql(slow)
    assert time.perf_counter() - t < 10
    code, out = attack.kit.cli("query", slow, "--store", str(attack.root), "--timeout", "1")
    assert code == 1 and out.strip().splitlines() == [
        "loopgap: error: query failed: timed out after 1 s (loopgap query --timeout, [query] timeout_s)"]
    # The connection is usable after a timeout, and a late timer does not interrupt the next query.
    with open_store(attack.root).connect() as con:
        with pytest.raises(QueryError, match="timed out"):
            con.sql(slow, timeout_s=0.3)
        for _ in range(3):
            assert con.sql("select 1 as a", timeout_s=0.05).num_rows == 1


def test_memory_cap_stops_a_huge_aggregate_issue11(attack: SimpleNamespace, tmp_path: Path) -> None:
    huge = "select list(range) from range(400000000)"
    t = time.perf_counter()
    with pytest.raises(QueryError, match=r"out of memory \(256MiB"):
        open_store(attack.root, QueryConfig(memory_limit="256MiB")).sql(huge)
    assert time.perf_counter() - t < 30
    # The cap also bounds the result handed back to Python, not only DuckDB's own buffers.
    with pytest.raises(QueryError, match="result larger than the memory limit"):
        open_store(attack.root, QueryConfig(memory_limit="64MiB")).sql("select range from range(20000000)")
    config = tmp_path / "loopgap.toml"
    config.write_text('[query]\nmemory_limit = "256MiB"\n')
    code, out = attack.kit.cli("--config", str(config), "query", huge, "--store", str(attack.root))
    lines = out.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "out of memory (256MiB" in lines[0]


def test_query_config_section() -> None:
    cfg = config_from_dict({"query": {"timeout_s": 5, "memory_limit": "2GiB", "threads": 2}}).config.query
    assert cfg == QueryConfig(timeout_s=5.0, memory_limit="2GiB", threads=2)
    # Every unit the config accepts is one DuckDB accepts.
    con = duckdb.connect()
    for unit in ("KB", "MB", "GB", "TB", "KiB", "MiB", "GiB", "TiB"):
        con.execute(f"SET memory_limit = '1{unit}'")
    con.close()


def test_damaged_manifest_entry_stops_heal_and_deletes_nothing_issue11(store_kit: SimpleNamespace,
                                                                       tmp_path: Path) -> None:
    # The campaign overwrote an entry with COPY (now refused); a hand-damaged or half-restored entry has the
    # same effect: heal took that episode's parts for orphans and deleted them (episodes 12 -> 11).
    root = store_kit.ingested(tmp_path / "store")
    entry, other = sorted(manifest_dir(root).glob("*.json"))
    more = store_kit.make_logs(tmp_path / "more", ("zz@9",), seed=7)
    good = entry.read_bytes()
    for content in (b'{"source_id":"x"}\n', b"source_id\nx\n", b"[1, 2]", b"", other.read_bytes()):
        entry.write_bytes(content)
        before = store_kit.snapshot(root)
        with pytest.raises(StoreError, match=f"manifest entry {entry.name} is damaged"):
            ingest_paths([more], root)
        assert store_kit.snapshot(root) == before
        code, out = store_kit.cli("ingest", str(more), "--store", str(root))
        lines = out.strip().splitlines()
        assert code == 1 and len(lines) == 1 and "is damaged" in lines[0], out
        assert store_kit.snapshot(root) == before
    entry.write_bytes(good)
    ingest_paths([more], root)
    assert open_store(root).row_counts()["episodes"] == 3
