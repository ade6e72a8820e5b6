"""Every named query on a Longest6-scale store, timed against a trivial query through the same path.

The store is the study's default: 16 models x 36 routes x 1 km (576 episodes), simulated, ingested and
recomputed with the library. Building it takes about ten minutes on two cores, so it is built once into
``build/bench_named_queries/`` (under the ignored ``/build/``) and reused; ``--store PATH`` times an existing
store instead.

Each query runs as a user runs it, with its default parameters, two ways: one-shot,
``loopgap.queries.run_named(root, name)`` (the store opened, the sandbox set up, the statement run and its result
collected: what ``loopgap query --name`` costs), and in a session, ``run_named(store, name)`` on one open
:class:`~loopgap.store.Store`, whose kept connection has read the Parquet footers and the small tables before.
The baseline is ``select count(*) from episodes`` through the same path (``run_query``), measured in the same run, so
the difference is the query's own work. Each time is the best of ``--reps`` runs (default 3). The issue's target is
under one second per query on 576 episodes.

Run: ``.venv/bin/python benchmarks/bench_named_queries.py [--store PATH] [--reps 3]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

from loopgap.config import AppConfig
from loopgap.errors import LoopgapError
from loopgap.queries import catalog, run_named, run_query

TARGET_S = 1.0
BASELINE_SQL = "select count(*) as n from episodes"
CACHE = Path(__file__).resolve().parents[1] / "build" / "bench_named_queries"


def best(fn: Callable[[], object], reps: int) -> tuple[float, object]:
    """The fastest of ``reps`` runs (seconds) and the last result."""
    out, result = float("inf"), None
    for _ in range(reps):
        t = time.perf_counter()
        result = fn()
        out = min(out, time.perf_counter() - t)
    return out, result


def build_store(cache: Path, jobs: int) -> Path:
    """Simulate, ingest and recompute the 16 x 36 x 1 km study under ``cache`` (once; reused after)."""
    from loopgap.ingest import ingest_paths
    from loopgap.pipeline.runner import recompute
    from loopgap.sim import simulate_study

    root, runs, done = cache / "store", cache / "runs", cache / "complete"
    if done.exists():
        return root
    print(f"building the Longest6-scale store under {cache} (16 models x 36 routes x 1 km, 576 episodes): "
          "about 10 minutes on 2 cores, once", flush=True)
    t = time.perf_counter()
    simulate_study(runs, models=16, routes=36, route_length_m=1000.0, jobs=jobs)
    print(f"  simulated in {time.perf_counter() - t:.0f} s", flush=True)
    ingest_paths([runs], root, jobs=jobs)
    print(f"  ingested in {time.perf_counter() - t:.0f} s", flush=True)
    recompute(root, AppConfig(), jobs=jobs)
    print(f"  recomputed in {time.perf_counter() - t:.0f} s", flush=True)
    done.write_text("ok\n")
    return root


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=None, help="time this store instead of building one")
    ap.add_argument("--reps", type=int, default=3, help="runs per query; the best counts")
    ap.add_argument("--jobs", type=int, default=0, help="worker processes to build the store (0: one per core)")
    args = ap.parse_args()
    root = args.store if args.store is not None else build_store(CACHE, args.jobs)

    counts = run_query(root, "select (select count(*) from episodes) as episodes, (select count(*) from "
                             "detections) as detections, (select count(*) from matches) as matches")
    row = counts.to_pylist()[0]
    print(f"store {root}: {row['episodes']:,} episodes, {row['detections']:,} detections, "
          f"{row['matches']:,} matches rows")
    base_s, _ = best(lambda: run_query(root, BASELINE_SQL), args.reps)
    print(f"baseline ({BASELINE_SQL}): {base_s * 1e3:.0f} ms, best of {args.reps}\n")
    print("one-shot: run_named(root, name), a connection of its own per call (loopgap query --name);\n"
          "session: run_named(store, name) on one open Store, as in a notebook (its connection is kept, so\n"
          "Parquet footers and the small tables are read once; best of the calls after the first)\n")
    print(f"{'query':28s} {'one-shot ms':>11s} {'- baseline':>10s} {'session ms':>10s} {'rows':>7s}  "
          f"< {TARGET_S:g} s (one-shot / session)")
    slow: list[str] = []
    slow_session: list[str] = []
    from loopgap.store import open_store

    with open_store(root) as store:
        for name in catalog():
            try:
                t, result = best(lambda name=name: run_named(root, name), args.reps)
                run_named(store, name)  # the session's first call reads what it keeps
                ts, _ = best(lambda name=name: run_named(store, name), args.reps)
            except LoopgapError as exc:  # a store that lacks what a query reads: say so and time the others
                slow.append(name)
                slow_session.append(name)
                print(f"{name:28s} error: {exc}")
                continue
            rows = result.num_rows  # type: ignore[attr-defined]
            if t >= TARGET_S:
                slow.append(name)
            if ts >= TARGET_S:
                slow_session.append(name)
            print(f"{name:28s} {t * 1e3:11.0f} {(t - base_s) * 1e3:10.0f} {ts * 1e3:10.0f} {rows:7d}  "
                  f"{'yes' if t < TARGET_S else 'NO'} / {'yes' if ts < TARGET_S else 'NO'}")
    n = len(catalog())
    print(f"\none-shot: {n - len(slow)} of {n} under {TARGET_S:g} s" + (f" (over: {', '.join(slow)})" if slow else ""))
    print(f"session: {n - len(slow_session)} of {n} under {TARGET_S:g} s"
          + (f" (over: {', '.join(slow_session)})" if slow_session else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
