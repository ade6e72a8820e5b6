"""The batch job's incremental cost (issue 15): a run with nothing new, and a run after one new log, each
against a full run of the same store, all measured in one run.

Targets: a run with nothing new returns in < 2 s on a 576-episode store; adding one episode costs <= 5 % of a
full recompute (the cost grows with the new data, not with the store).

By default it simulates a study (16 models x 6 routes x 300 m), names its log directory in ``[ingest]
log_dirs`` and times, with the same configuration:

* ``full``: the first run (ingest, every stage, the report);
* ``forced``: ``--force`` (every stage again, the logs already ingested: the full recompute);
* ``idle``: nothing new, in this process and as a fresh ``loopgap recompute`` process (imports included);
* ``one new``: one more log (a 17th profile on route 0) dropped into the log directory.

``--store`` times ``idle`` and ``forced`` on an existing store instead (e.g. the Longest6-scale one), and
``--add LOG`` also times adding that log (copied into a temporary log directory).

    python benchmarks/bench_batch.py [--models 16 --routes 6 --route-length 300] [--jobs 2]
    python benchmarks/bench_batch.py --store /path/to/l6-store [--add new.mcap] [--skip-forced]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from loopgap.batch.job import JobReport, run_job
from loopgap.config import AppConfig, IngestConfig
from loopgap.sim import simulate_study


def _timed(label: str, fn: object) -> tuple[float, JobReport]:
    t0 = time.perf_counter()
    out = fn()  # type: ignore[operator]
    dt = time.perf_counter() - t0
    print(f"  {label:<28} {dt:8.2f} s   ran: {', '.join(out.ran) or 'nothing'}; computed {out.record.computed}")
    return dt, out


def _cli_idle(store: Path, cfg_file: Path | None) -> float:
    args = [sys.executable, "-m", "loopgap", *(["--config", str(cfg_file)] if cfg_file else []), "recompute",
            "--store", str(store)]
    t0 = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=int, default=16)
    ap.add_argument("--routes", type=int, default=6)
    ap.add_argument("--route-length", type=float, default=300.0)
    ap.add_argument("--jobs", type=int, default=0)
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--add", type=Path, default=None)
    ap.add_argument("--skip-forced", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        if args.store is None:
            logs, store = tmp / "logs", tmp / "store"
            sim = simulate_study(logs, models=args.models, routes=args.routes, route_length_m=args.route_length,
                                 seed=0, jobs=0)
            print(f"{len(sim.files)} logs simulated ({sim.frames} frames)")
            extra = tmp / "extra"
            simulate_study(extra, models="prior-s0-000", routes=1, route_length_m=args.route_length, seed=0, jobs=1)
            new_logs = sorted(extra.rglob("*.mcap"))
        else:
            store, logs = args.store, tmp / "logs"
            logs.mkdir()
            new_logs = [args.add] if args.add else []
        cfg = AppConfig(ingest=IngestConfig(log_dirs=(str(logs),)))
        cfg_file = tmp / "loopgap.toml"
        cfg_file.write_text(f'[ingest]\nlog_dirs = ["{logs}"]\n')
        print(f"store {store}")
        full = 0.0
        if args.store is None:
            full, _ = _timed("full (first run)", lambda: run_job(store, cfg, jobs=args.jobs))
        forced = None
        if not args.skip_forced:
            forced, _ = _timed("forced (--force)", lambda: run_job(store, cfg, jobs=args.jobs, force="all"))
        idle, _ = _timed("idle, in process", lambda: run_job(store, cfg, jobs=args.jobs))
        cli = _cli_idle(store, cfg_file)
        print(f"  {'idle, loopgap recompute':<28} {cli:8.2f} s   (a fresh process: imports included)")
        if new_logs:
            for f in new_logs:
                dest = logs / "new" / f.name
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, dest)
            one, rep = _timed("one new log", lambda: run_job(store, cfg, jobs=args.jobs))
            if forced:
                print(f"  one new log / forced = {one / forced:.1%} (target <= 5 %)")
            assert rep.record.ingested == len(new_logs)
        print(f"  idle: {idle:.2f} s in process, {cli:.2f} s as a command (target < 2 s)")
        if full and forced:
            print(f"  first run {full:.1f} s, forced {forced:.1f} s")


if __name__ == "__main__":
    main()
