"""Closed-loop simulator throughput, the projected time of the default study, the demo study, and memory.

Targets (issue 3): the default Longest6-scale study (16 models x 36 routes x 1 km at 10 Hz) in under 5
minutes on this 2-core machine; the demo study (16 x 12 short routes) in under 60 s; memory flat in the
number of episodes.

Measured here:

* frames simulated per CPU-second (one process = one core; ``time.process_time``, so that other jobs on a
  shared machine do not distort it), on ``--routes`` full-length routes with all 16 models in lockstep;
* the projected wall time of the default study = its frame count (measured frames per episode x 576) /
  (frames per CPU-second x cores);
* peak RSS after each route (it must not grow with the number of episodes);
* the demo study's wall time with one worker per core.

    python benchmarks/bench_sim.py [--routes 2] [--route-length 1000] [--skip-demo]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time

from loopgap.config import SimConfig
from loopgap.sim import DEMO_STUDY, simulate_study


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--routes", type=int, default=2)
    ap.add_argument("--route-length", type=float, default=1000.0)
    ap.add_argument("--skip-demo", action="store_true")
    args = ap.parse_args()
    default = SimConfig()
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        frames = 0
        cpu = 0.0
        episodes = 0
        rss = []
        # One route at a time (route 0 of seed r), in this process, so the RSS after each says whether memory
        # grows with the number of episodes.
        for r in range(args.routes):
            c0 = time.process_time()
            res = simulate_study(f"{tmp}/study_{r}", models=16, routes=1, route_length_m=args.route_length, seed=r,
                                 jobs=1)
            cpu += time.process_time() - c0
            frames += res.frames
            episodes += len(res.episodes)
            rss.append(_rss_mb())
        fps = frames / cpu
        per_episode = frames / episodes
        scale = args.route_length / default.route_length_m
        study_frames = per_episode / scale * default.models * default.routes * default.repetitions
        print(f"closed loop: {frames} frames of {episodes} episodes ({args.route_length:.0f} m routes, 16 models in "
              f"lockstep) in {cpu:.1f} CPU-s")
        print(f"  {fps:.0f} frames/s per core; {per_episode:.0f} frames per episode")
        print(f"  projected default study (16 x 36 x 1 km at 10 Hz, {study_frames / 1e6:.2f} M frames) on {cores} "
              f"cores: {study_frames / (fps * cores):.0f} s (target < 300 s)")
        print("  peak RSS after each route (MB): " + ", ".join(f"{x:.0f}" for x in rss))
        if not args.skip_demo:
            t0 = time.perf_counter()
            demo = simulate_study(f"{tmp}/demo", models=16, jobs=0, **DEMO_STUDY)  # type: ignore[arg-type]
            wall = time.perf_counter() - t0
            print(f"demo study (16 x {DEMO_STUDY['routes']} x {DEMO_STUDY['route_length_m']:.0f} m, {cores} workers): "
                  f"{demo.frames} frames in {wall:.1f} s (target < 60 s)")


if __name__ == "__main__":
    main()
