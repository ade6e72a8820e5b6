"""The SQL sandbox against plain DuckDB on ordinary queries, measured in the same run on the same store.

The store is built here: 24 logs (4 models x 6 routes, 400 frames x 30 ground truths, 30 detections and 15
tracks each; 288 000 detections) written with EpisodeWriter and ingested. Each query is timed, best of 7, as a
user runs it from Python, connection included:

* ``sandbox``: ``Store.sql`` (a fresh sandboxed in-memory DuckDB over the files present, the statement check,
  the timeout timer, the result collected batch by batch under the memory cap);
* ``catalog``: plain DuckDB on ``catalog.duckdb`` (read-only; its views read the parts through globs), what
  ``Store.sql`` did before the sandbox and what any DuckDB client does;
* ``plain``: plain DuckDB in memory with the same views over the same file lists, without the sandbox's
  settings: the sandbox's own cost.

Then the same queries on a connection opened once (``Store.connect()`` against an open ``catalog.duckdb``
connection), which leaves out the fixed cost of starting a DuckDB instance: the sandbox's effect on running a
query (its settings, the statement check, the timer, the capped result collection).

Last, the issue-13 target: 20 consecutive :meth:`Store.sql` calls on the demo store (192 episodes; built once
with ``run_demo`` under ``build/bench_query/``, or ``--demo-store PATH``) in under 0.5 s in all, against the
same 20 calls each on a new connection (what every call cost before the Store kept one).

Ratios below 1 are faster than the baseline. Run: ``.venv/bin/python benchmarks/bench_query.py`` (about a
minute on two cores, plus about two the first time, to build the demo store; ``--logs N`` for another size).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import duckdb

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ingest import write_log  # noqa: E402 - the house's benchmark logs
from loopgap.ingest import ingest_paths  # noqa: E402
from loopgap.store import open_store  # noqa: E402
from loopgap.store.catalog import create_views  # noqa: E402
from loopgap.store.layout import CATALOG_FILE, glob_escape, manifest_files, table_files  # noqa: E402
from loopgap.store.schemas import TABLES  # noqa: E402

QUERIES = {
    "count per model": "select model, count(*) as n from detections group by model order by model",
    "filtered aggregate": "select model, avg(score) as s, max(x_m) as x from detections where class = 'car' "
                          "and score > 0.5 group by model order by model",
    "join frames": "select d.model, count(*) as n from detections d join frames f using (episode_id, frame_idx) "
                   "where f.speed_mps > 1 group by 1 order by 1",
    "point lookup": "select * from detections where frame_idx = 10 and episode_id = "
                    "(select min(episode_id) from episodes)",
    "10k rows out": "select episode_id, frame_idx, x_m, y_m, score from detections limit 10000",
    "manifest": "select status, count(*) as n from manifest group by status",
    "select 1": "select 1 as one",
}


def best(fn, reps: int = 7) -> float:  # noqa: ANN001
    out = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t)
    return out


def plain_sources(root: Path) -> dict[str, list[str]]:
    sources = {name: [glob_escape(p) for p in table_files(root, name)] for name in TABLES}
    sources["manifest"] = [glob_escape(p) for p in manifest_files(root)]
    return sources


DEMO_CACHE = Path(__file__).resolve().parents[1] / "build" / "bench_query"
#: Ordinary notebook queries, run in turn 20 times in all.
NOTEBOOK = (
    "select model, avg(driving_score) as ds from outcome group by model order by model",
    "select model, value from model_metrics where metric = 'NDS' and class = 'all' and distance_bin = 'all' "
    "and aggregation = 'route_mean' order by model",
    "select count(*) as n from detections where score > 0.5",
    "select route_id, min(driving_score) as worst from outcome group by route_id order by worst limit 5",
)


def demo_store() -> Path:
    """The demo study's store, built once with the demo's own code (``loopgap demo`` at its default size)."""
    from loopgap.config import AppConfig
    from loopgap.demo import run_demo

    root = DEMO_CACHE / "store"
    if not (DEMO_CACHE / "complete").exists():
        print(f"building the demo store under {DEMO_CACHE} (about two minutes, once)", flush=True)
        run_demo(DEMO_CACHE, AppConfig())
        (DEMO_CACHE / "complete").touch()
    return root


def repeated_calls(root: Path) -> None:
    calls = [NOTEBOOK[i % len(NOTEBOOK)] for i in range(20)]

    def kept() -> None:
        with open_store(root) as store:
            for q in calls:
                store.sql(q)

    def fresh() -> None:
        store = open_store(root)
        for q in calls:
            with store.connect() as con:
                con.sql(q)

    kept()  # warm the OS's file cache for both
    t_kept, t_fresh = best(kept, reps=5), best(fresh, reps=5)
    print(f"20 consecutive Store.sql calls on the demo store ({root}): {t_kept:.3f} s in all (target < 0.5 s: "
          f"{'met' if t_kept < 0.5 else 'NOT met'}); a new connection per call: {t_fresh:.3f} s; "
          f"ratio {t_kept / t_fresh:.2f}\n")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=24)
    ap.add_argument("--demo-store", type=Path, default=None, help="an existing demo store (default: build one)")
    args = ap.parse_args()
    repeated_calls(args.demo_store or demo_store())
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        logs = tmp / "logs"
        logs.mkdir()
        for i in range(args.logs):
            write_log(logs / f"ep{i:03d}.mcap", i, frames=400, boxes=30, route=i % 6)
        root = tmp / "store"
        ingest_paths([logs], root, jobs=2)
        store = open_store(root)
        sources = plain_sources(root.resolve())
        n_det = store.sql("select count(*) as n from detections").column("n")[0].as_py()
        print(f"store: {args.logs} episodes, {n_det} detections")

        def sandbox(q: str) -> object:
            # A fresh Store per call, as `loopgap query` runs: the connection's cost is included.
            with open_store(root) as fresh:
                return fresh.sql(q)

        def catalog(q: str) -> object:
            con = duckdb.connect(str(root / CATALOG_FILE), read_only=True)
            try:
                return con.sql(q).to_arrow_table()
            finally:
                con.close()

        def plain(q: str) -> object:
            con = duckdb.connect(":memory:")
            try:
                create_views(con, sources)  # type: ignore[arg-type]
                return con.sql(q).to_arrow_table()
            finally:
                con.close()

        for q in QUERIES.values():  # the same rows from all three (sums may differ in the last bit), warm caches
            a, b, c = sandbox(q), catalog(q), plain(q)
            assert a.num_rows == b.num_rows == c.num_rows, q  # type: ignore[attr-defined]
        print(f"{'query':20s} {'sandbox ms':>10s} {'catalog ms':>10s} {'plain ms':>9s} "
              f"{'sandbox/catalog':>16s} {'sandbox/plain':>14s}")
        ratios_c, ratios_p = [], []
        for name, q in QUERIES.items():
            ts, tc, tp = best(lambda q=q: sandbox(q)), best(lambda q=q: catalog(q)), best(lambda q=q: plain(q))
            ratios_c.append(ts / tc)
            ratios_p.append(ts / tp)
            print(f"{name:20s} {ts * 1e3:10.1f} {tc * 1e3:10.1f} {tp * 1e3:9.1f} {ts / tc:16.2f} {ts / tp:14.2f}")
        print(f"ratio range: sandbox/catalog {min(ratios_c):.2f}-{max(ratios_c):.2f}, "
              f"sandbox/plain {min(ratios_p):.2f}-{max(ratios_p):.2f}")

        print("\non an open connection")
        print(f"{'query':20s} {'sandbox ms':>10s} {'catalog ms':>10s} {'sandbox/catalog':>16s}")
        open_ratios = []
        with store.connect() as box:
            cat = duckdb.connect(str(root / CATALOG_FILE), read_only=True)
            try:
                for name, q in QUERIES.items():
                    ts = best(lambda q=q: box.sql(q))
                    tc = best(lambda q=q: cat.sql(q).to_arrow_table())
                    open_ratios.append(ts / tc)
                    print(f"{name:20s} {ts * 1e3:10.1f} {tc * 1e3:10.1f} {ts / tc:16.2f}")
            finally:
                cat.close()
        print(f"ratio range on an open connection: sandbox/catalog {min(open_ratios):.2f}-{max(open_ratios):.2f}")


if __name__ == "__main__":
    main()
