"""Ingest + recompute of one simulated study on the local executor and on a Dask cluster, in one run.

Four executors on the same logs, each run into a fresh store: the local executor with ``--jobs 1`` (in this process) and
``--jobs 2`` (the process pool), and a ``distributed.LocalCluster`` of 1 and of 2 worker processes (one thread
each, as docs/scale-out.md recommends) on 127.0.0.1. The cluster is started before its clock starts: its
start-up, a few seconds, is paid once per cluster, not per run. Each run is split into ingest, the per-episode
stages (until the last episode is written) and the store-wide stages (aggregate, correlate, packing and the
catalog, on the client whatever the executor). On the cluster, Dask's task stream says how many tasks ran and how
long they computed, which gives the time spent outside the tasks (scheduling, sending arguments and results,
the client's commits).

Each executor runs ``--repeat`` times (3), interleaved with the others, each into a fresh store, and each
phase's shortest time is shown: on a shared machine the least disturbed run is the closest to the executor's
own cost. Prints the times and
the ratios asked for by issue 15: 2 workers over 1, and dask over local at equal workers.

Run: ``.venv/bin/python benchmarks/bench_dask.py [--models 16 --routes 6 --length 300 --repeat 3]`` (about 6
minutes on two cores at the default size, 96 episodes).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import shutil
import tempfile
import time
import warnings
from collections import defaultdict
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from loopgap.config import AppConfig, ExecutorConfig
from loopgap.ingest import ingest_paths
from loopgap.pipeline.runner import recompute
from loopgap.sim import simulate_study


def one_run(logs: Path, store: Path, cfg: AppConfig, jobs: int) -> dict[str, float]:
    t0 = time.perf_counter()
    report = ingest_paths([logs], store, jobs=jobs, executor=cfg.executor)
    assert report.quarantined == 0, report
    t1 = time.perf_counter()
    last = [t1]
    rc = recompute(store, cfg, jobs=jobs, progress=lambda _d, _t: last.__setitem__(0, time.perf_counter()))
    t2 = time.perf_counter()
    assert rc.computed > 0 and rc.correlations > 0
    return {"ingest": t1 - t0, "episodes": last[0] - t1, "fanned out": last[0] - t0, "store-wide": t2 - last[0],
            "total": t2 - t0}


def best(runs: list[dict[str, float]]) -> dict[str, float]:
    """Each phase's shortest time over the repeats (the machine is shared: the least disturbed run)."""
    return {k: min(r[k] for r in runs) for k in runs[0]}


def task_stream(data: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per kind of task (ingest's files, the per-episode batches): how many, and seconds per action."""
    tasks: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for rec in data:
        kind = "ingest" if "_process_in_worker" in rec["key"] else "episodes"
        tasks[kind]["n"] += 1
        for ss in rec["startstops"]:
            tasks[kind][ss["action"]] += ss["stop"] - ss["start"]
    return {k: dict(v) for k, v in tasks.items()}


def all_runs(logs: Path, tmp: Path, cfg: AppConfig, repeat: int
             ) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, Any]]]:
    """Every executor ``repeat`` times, interleaved (one round of all four, then the next), so that a burst of
    load from elsewhere disturbs one run of each rather than every run of one."""
    from distributed import Client, LocalCluster, get_task_stream

    with ExitStack() as stack:
        clients = {}
        for workers in (1, 2):
            cluster = stack.enter_context(LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                       dashboard_address=":0", host="127.0.0.1"))
            client = stack.enter_context(Client(cluster, set_as_default=False))
            client.wait_for_workers(workers)
            # Warm the workers' imports (pyarrow, polars, the metric kernels), as a long-lived cluster has them.
            client.run(__import__, "loopgap.pipeline.runner")
            client.run(__import__, "loopgap.ingest.workers")
            clients[f"dask {workers} worker(s)"] = (client, dataclasses.replace(
                cfg, executor=ExecutorConfig(kind="dask", scheduler=cluster.scheduler_address)))
        runs: dict[str, list[dict[str, float]]] = defaultdict(list)
        streams: dict[str, dict[str, Any]] = {}
        for i in range(repeat):
            for jobs in (1, 2):
                store = tmp / f"local{jobs}-{i}"
                runs[f"local jobs={jobs}"].append(one_run(logs, store, cfg, jobs))
                shutil.rmtree(store)
            for name, (client, run_cfg) in clients.items():
                store = tmp / f"{name.split()[1]}-{i}"
                with get_task_stream(client) as stream:
                    runs[name].append(one_run(logs, store, run_cfg, jobs=1))
                # The last round's tasks, beside that round's own wall times (not the best ones).
                streams[name] = {**task_stream(stream.data), "wall": runs[name][-1]}
                shutil.rmtree(store)
    return {name: best(r) for name, r in runs.items()}, streams


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=int, default=16)
    ap.add_argument("--routes", type=int, default=6)
    ap.add_argument("--length", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each executor; each phase's best is shown")
    args = ap.parse_args()
    logging.getLogger("distributed").setLevel(logging.WARNING)
    # A study's undefined correlations (a constant outcome on a short route) are the report's business, not this.
    warnings.simplefilter("ignore", UserWarning)
    cfg = AppConfig()
    tmp = Path(tempfile.mkdtemp(prefix="bench_dask_"))
    try:
        t = time.perf_counter()
        sim = simulate_study(tmp / "logs", models=args.models, routes=args.routes, route_length_m=args.length,
                             seed=0, jobs=2)
        n = len(list((tmp / "logs").rglob("*.mcap")))
        size = sum(p.stat().st_size for p in (tmp / "logs").rglob("*.mcap")) / 1e6
        print(f"study: {args.models} models x {args.routes} routes x {args.length:g} m = {n} logs, {size:.1f} MB "
              f"(simulated in {time.perf_counter() - t:.0f} s; {type(sim).__name__})")
        results, streams = all_runs(tmp / "logs", tmp, cfg, args.repeat)
        # "fanned out": ingest and the per-episode stages, the part the executor runs.
        cols = ("ingest", "episodes", "fanned out", "store-wide", "total")
        print(f"\n{'run':<20}" + "".join(f"{c:>12}" for c in cols) + f"   (seconds, best of {args.repeat})")
        for name, r in results.items():
            print(f"{name:<20}" + "".join(f"{r[c]:>12.2f}" for c in cols))
        print("\nratios (time over time; < 1 is faster)")
        pairs = (("dask 2 worker(s)", "dask 1 worker(s)", "dask: 2 workers over 1"),
                 ("local jobs=2", "local jobs=1", "local: jobs=2 over jobs=1"),
                 ("dask 1 worker(s)", "local jobs=1", "1 worker: dask over local"),
                 ("dask 2 worker(s)", "local jobs=2", "2 workers: dask over local"))
        for a, b, label in pairs:
            print(f"{label:<28}" + "".join(f"{c} {results[a][c] / results[b][c]:.2f}  " for c in cols))
        print("\nwhere a dask run's time goes (the last round's task stream: tasks, seconds computing in them, "
              "that run's wall time, and the rest)")
        for name, stream in streams.items():
            workers = int(name.split()[1])
            for kind in ("ingest", "episodes"):
                s = stream.get(kind, {})
                compute = s.get("compute", 0.0)
                other = {k: round(v, 3) for k, v in s.items() if k not in ("n", "compute")}
                wall = stream["wall"][kind]
                print(f"{name:<20}{kind:<10} {int(s.get('n', 0)):>4} tasks, {compute:7.2f} s computing "
                      f"({compute / max(n, 1) * 1000:.0f} ms per episode), wall {wall:.2f} s, outside the tasks "
                      f"{wall - compute / workers:.2f} s; {other}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
