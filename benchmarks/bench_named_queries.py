"""Every named query on a Longest6-scale store, timed against a trivial query through the same path.

The store is the study's default: 16 models x 36 routes x 1 km (576 episodes), simulated, ingested and
recomputed with the library. Building it takes about ten minutes on two cores, so it is built once into
``build/bench_named_queries/`` (under the ignored ``/build/``) and reused; ``--store PATH`` times an existing
store instead.

Each query runs as a user runs it, ``loopgap.queries.run_named(root, name)`` with its default parameters: the
store opened, the sandbox set up, the statement run and its result collected. The baseline is
``select count(*) from episodes`` through the same path (``run_query``), measured in the same run, so the
difference is the query's own work. Each time is the best of ``--reps`` runs (default 3). The issue's target is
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
    print(f"{'query':28s} {'ms':>7s} {'- baseline':>10s} {'rows':>7s}  < {TARGET_S:g} s")
    slow = []
    for name in catalog():
        try:
            t, result = best(lambda name=name: run_named(root, name), args.reps)
        except LoopgapError as exc:  # a store that lacks what a query reads: say so and time the others
            slow.append(name)
            print(f"{name:28s} error: {exc}")
            continue
        rows = result.num_rows  # type: ignore[attr-defined]
        ok = t < TARGET_S
        if not ok:
            slow.append(name)
        print(f"{name:28s} {t * 1e3:7.0f} {(t - base_s) * 1e3:10.0f} {rows:7d}  {'yes' if ok else 'NO'}")
    print(f"\n{len(catalog()) - len(slow)} of {len(catalog())} under {TARGET_S:g} s"
          + (f"; over or failed: {', '.join(slow)}" if slow else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
