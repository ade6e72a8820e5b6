"""Ingest throughput against the limit measured in the same run on the same files.

Limit: mcap's own reader iterating the box topics (``iter_messages(topics=...)``) plus ``orjson.loads`` of
each box message, i.e. the least any JSON ingest must do. Ingest: ``_process`` on one core (read, hash,
decode, check, build every table, write Parquet), then ``ingest_paths`` with ``--jobs 1`` and ``--jobs 2``.
Also: the same episodes with LiDAR against without; peak memory with 1 file against many; and a re-run over
an unchanged directory of 500 logs; and where one core's time goes per log, step by step, against the limit's
two parts. Logs are generated with EpisodeWriter (seeded).

Run: ``.venv/bin/python benchmarks/bench_ingest.py`` (about a minute on two cores).
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson
from mcap.reader import make_reader

from loopgap.ingest import ingest_paths
from loopgap.ingest.workers import process as _process
from loopgap.logs import EpisodeMeta, EpisodeWriter

BOX_TOPICS = ["/ground_truth/objects", "/perception/detections", "/perception/tracks"]


def write_log(path: Path, seed: int, frames: int, boxes: int, lidar_points: int = 0, route: int = 0) -> int:
    rng = np.random.default_rng(seed)
    meta = EpisodeMeta(model=f"bench@{seed % 4}", route_id=route, town="Town01", repetition=seed // 4)
    n = 0
    with EpisodeWriter(path, meta) as w:
        w.write_route(0, route_id=route, town="Town01", x_m=[0, 500.0], y_m=[0, 0.0], target_speed_mps=[8, 8])
        for k in range(frames):
            w.write_ego(k, x_m=0.8 * k, y_m=0.0, yaw_rad=0.0, speed_mps=8.0)
            b = np.column_stack([rng.uniform(-50, 50, (boxes, 3)), rng.uniform(1, 5, (boxes, 3)),
                                 rng.uniform(-3, 3, boxes)])
            w.write_ground_truth(k, ids=np.arange(boxes), classes=rng.integers(0, 2, boxes), boxes=b,
                                 velocities=rng.normal(size=(boxes, 2)))
            w.write_detections(k, classes=rng.integers(0, 2, boxes), boxes=b + 0.1, scores=rng.uniform(0, 1, boxes),
                               velocities=rng.normal(size=(boxes, 2)))
            w.write_tracks(k, track_ids=np.arange(boxes // 2), classes=["car"] * (boxes // 2), boxes=b[: boxes // 2],
                           velocities=np.zeros((boxes // 2, 2)), ages=[k] * (boxes // 2), hits=[4] * (boxes // 2))
            w.write_waypoints(k, np.column_stack([np.arange(1, 11) * 2.0, np.zeros(10)]))
            w.write_waypoints(k, np.column_stack([np.arange(1, 11) * 2.0, np.zeros(10)]), given="ground_truth")
            if lidar_points:
                w.write_lidar(k, rng.normal(size=(lidar_points, 4)).astype(np.float32))
            n += 2 * boxes + boxes // 2
        w.write_outcome(frames - 1, status="Completed", driving_score=80.0, route_completion=100.0,
                        infraction_penalty=0.8, route_length_m=500.0, duration_s=frames / 10)
    return n


def limit_seconds(files: list[Path]) -> float:
    t = time.perf_counter()
    for f in files:
        with f.open("rb") as fh:
            for _s, _c, m in make_reader(fh).iter_messages(topics=BOX_TOPICS, log_time_order=False):
                orjson.loads(m.data)
    return time.perf_counter() - t


def decoded_limit_seconds(files: list[Path]) -> float:
    """For reference: the limit's read, with every box column also turned into a numpy array.

    The issue quotes "orjson decoded about 0.48 M boxes/s"; parsing alone runs at about 1.2 M boxes/s here, so
    its figure must include building columns. This is that measurement, reported beside the target's.
    """
    t = time.perf_counter()
    for f in files:
        with f.open("rb") as fh:
            for _s, _c, m in make_reader(fh).iter_messages(topics=BOX_TOPICS, log_time_order=False):
                d = orjson.loads(m.data)
                for key, value in d.items():
                    if isinstance(value, list):
                        np.asarray(value, dtype=object if key == "class" else np.float64)
    return time.perf_counter() - t


def breakdown_ms(files: list[Path], root: Path) -> dict[str, float]:
    """Milliseconds per log of each step of ``_process``, each the best of 3 passes over the files."""
    from loopgap.ingest.columns import decode_topic
    from loopgap.ingest.episode import DECODED_TOPICS, HEAVY_TOPICS, _sorted_payloads, convert
    from loopgap.ingest.workers import episode_provenance as _episode_provenance
    from loopgap.logs.reader import LogFile
    from loopgap.store.io import discard, stage

    topics = {s.topic for s in DECODED_TOPICS}
    import simdjson

    parser = simdjson.Parser()
    list_topics = {s.topic for s in DECODED_TOPICS if any(f.column for f in s.fields)}
    steps = dict.fromkeys(("open + hash", "read chunks", "parse alone", "orjson box topics", "decode + check",
                           "assemble tables", "write 8 parts"), float("inf"))
    for _ in range(3):
        acc = dict.fromkeys(steps, 0.0)
        for f in files:
            t0 = time.perf_counter()
            log = LogFile(str(f), set(HEAVY_TOPICS))
            t1 = time.perf_counter()
            raw = log.read(topics)
            t2 = time.perf_counter()
            payloads = [_sorted_payloads(raw, s.topic) for s in DECODED_TOPICS]
            t3 = time.perf_counter()
            for s, p in zip(DECODED_TOPICS, payloads, strict=True):
                if s.topic in list_topics:  # as decode_topic parses them: simdjson, one message at a time
                    for m in p:
                        parser.parse(m)
                else:
                    list(map(orjson.loads, p))
            t4 = time.perf_counter()
            for topic in BOX_TOPICS:  # as the limit decodes them: one message at a time
                for m in raw.payloads[topic]:
                    orjson.loads(m)
            t4b = time.perf_counter()
            for s, p in zip(DECODED_TOPICS, payloads, strict=True):
                decode_topic(s, p)
            t5 = time.perf_counter()
            ep = convert(log, str(f), log.source_id, {})
            t6 = time.perf_counter()
            log.close()
            parts = [stage(root, t, _episode_provenance(d, str(f), 1) if t == "episodes" else d,
                           name=log.source_id, partition={"model": ep.meta.model}) for t, d in ep.tables.items()]
            t7 = time.perf_counter()
            discard(parts)
            acc["open + hash"] += t1 - t0
            acc["read chunks"] += t2 - t1
            acc["parse alone"] += t4 - t3
            acc["orjson box topics"] += t4b - t4
            acc["decode + check"] += t5 - t4b
            acc["assemble tables"] += (t6 - t5) - (t2 - t1) - (t5 - t4b)  # convert = read + decode + assemble
            acc["write 8 parts"] += t7 - t6
        steps = {k: min(v, acc[k] / len(files) * 1e3) for k, v in steps.items()}
    return steps


def floor_ms(files: list[Path], root: Path) -> dict[str, float]:
    """Milliseconds per log spent inside C libraries alone: what ingest costs with zero Python overhead.

    SHA-256 of the file, zstd decompression and CRC of every chunk ingest reads, parsing every message
    (simdjson for list topics, orjson for the rest), Parquet encoding of the eight parts into memory with
    the store's settings, and writing those bytes to new files. Best of 3 passes.
    """
    import hashlib

    import simdjson

    from loopgap.ingest.episode import DECODED_TOPICS, HEAVY_TOPICS, convert
    from loopgap.ingest.workers import episode_provenance as _episode_provenance
    from loopgap.logs.reader import LogFile, _decompress
    from loopgap.store.io import encode_parquet
    from loopgap.store.schemas import conform

    topics = {s.topic for s in DECODED_TOPICS}
    list_topics = {s.topic for s in DECODED_TOPICS if any(f.column for f in s.fields)}
    prepared = []
    for f in files:
        with LogFile(str(f), set(HEAVY_TOPICS)) as log:
            raw = log.read(topics)
            ep = convert(log, str(f), log.source_id, {})
        tables = {t: conform(_episode_provenance(d, str(f), 1) if t == "episodes" else d, t)
                  for t, d in ep.tables.items()}
        prepared.append((f, f.read_bytes(), raw, tables))
    parser = simdjson.Parser()
    root.mkdir(parents=True, exist_ok=True)
    steps = dict.fromkeys(("sha-256", "zstd + crc", "parse", "parquet encode", "file writes"), float("inf"))
    for rep in range(3):
        acc = dict.fromkeys(steps, 0.0)
        for i, (f, data, raw, tables) in enumerate(prepared):
            t0 = time.perf_counter()
            hashlib.sha256(data).hexdigest()
            t1 = time.perf_counter()
            with LogFile(str(f), set(HEAVY_TOPICS)) as log, memoryview(log._mm) as mv:
                t1b = time.perf_counter()
                for ci in log.summary.chunk_indexes:
                    ids = {log.summary.channels[c].topic for c in ci.message_index_offsets}
                    if ids & topics:
                        _decompress(mv, ci, str(f), True)
                t2 = time.perf_counter()
            for topic, payloads in raw.payloads.items():
                if topic in list_topics:
                    for m in payloads:
                        parser.parse(m)
                else:
                    list(map(orjson.loads, payloads))
            t3 = time.perf_counter()
            encoded = [encode_parquet(d, t) for t, d in tables.items()]
            t4 = time.perf_counter()
            for j, b in enumerate(encoded):
                with open(root / f"r{rep}_{i}_{j}.parquet", "wb") as fh:
                    fh.write(b)
            t5 = time.perf_counter()
            acc["sha-256"] += t1 - t0
            acc["zstd + crc"] += t2 - t1b
            acc["parse"] += t3 - t2
            acc["parquet encode"] += t4 - t3
            acc["file writes"] += t5 - t4
        steps = {k: min(v, acc[k] / len(files) * 1e3) for k, v in steps.items()}
    return steps


def ingest_seconds(files: list[Path], root: Path) -> float:
    t = time.perf_counter()
    for f in files:
        work = _process(str(f), str(root), frozenset(), {})
        if work.error:
            raise RuntimeError(work.error)
    return time.perf_counter() - t


def best(fn, reps: int = 3) -> float:  # noqa: ANN001
    return min(fn() for _ in range(reps))


def peak_rss_mb(paths: list[Path], root: Path) -> float:
    """Peak resident memory of a fresh process that ingests ``paths``.

    Read from the child's own VmHWM: ``getrusage``'s ru_maxrss survives exec on Linux, so it reported
    the benchmark process's size at fork time (214 MB once this process held more data) instead of the
    ingest's (about 150 MB).
    """
    code = ("import sys; from loopgap.ingest import ingest_paths; "
            "ingest_paths(sys.argv[2:], sys.argv[1], jobs=1); "
            "print(next(line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM')))")
    out = subprocess.run([sys.executable, "-c", code, str(root), *map(str, paths)], check=True,
                         capture_output=True, text=True).stdout
    return int(out.strip().splitlines()[-1]) / 1024


def sim_lidar_ratio(tmp: Path) -> None:
    """The LiDAR cost on logs from ``loopgap.sim`` (``loopgap simulate --lidar``), when the simulator exists."""
    try:
        from loopgap.sim.study import simulate_study
    except ImportError:
        print("loopgap.sim not available: LiDAR ratio on simulated logs skipped")
        return
    for name, lidar in (("sim", False), ("sim_lidar", True)):
        simulate_study(tmp / name, models=2, routes=2, route_length_m=150.0, jobs=1, seed=0, lidar=lidar)
    times = {}
    k = [0]
    for name in ("sim", "sim_lidar"):
        files = sorted((tmp / name).rglob("*.mcap"))

        def once(files: list[Path] = files, name: str = name) -> float:
            k[0] += 1
            return ingest_seconds(files, tmp / f"{name}_store{k[0]}")

        times[name] = (best(once), sum(f.stat().st_size for f in files) / 1e6)
    (t0, mb0), (t1, mb1) = times["sim"], times["sim_lidar"]
    print(f"loopgap.sim logs (2 models x 2 routes x 150 m): {t0:.3f} s for {mb0:.1f} MB without LiDAR, "
          f"{t1:.3f} s for {mb1:.1f} MB with -> {t1 / t0:.2f}x (target <= 1.3x)")


def sim_limit_ratio(tmp: Path) -> None:
    """Ingest against the limit on the simulator's 1 km logs (the default study's route length).

    Their messages are small (4-7 boxes, nulls in half the detections), so per-message costs weigh more on
    both sides than on the benchmark's 30-box messages.
    """
    from loopgap.sim.study import simulate_study

    simulate_study(tmp / "sim_1km", models=2, routes=2, route_length_m=1000.0, jobs=1, seed=0)
    files = sorted((tmp / "sim_1km").rglob("*.mcap"))
    lim = best(lambda: limit_seconds(files))
    k = [0]

    def once() -> float:
        k[0] += 1
        return ingest_seconds(files, tmp / f"sim_1km_store{k[0]}")

    ing = best(once)
    print(f"loopgap.sim logs (2 models x 2 routes x 1 km, {sum(f.stat().st_size for f in files) / 1e6:.1f} MB): "
          f"limit {lim / len(files) * 1e3:.1f} ms per log, ingest {ing / len(files) * 1e3:.1f} ms -> "
          f"{lim / ing * 100:.0f} % of the limit")


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_ingest_"))
    try:
        plain, heavy = tmp / "plain", tmp / "lidar"
        plain.mkdir()
        heavy.mkdir()
        n_files, n_jobs_files, frames, boxes, points = 6, 48, 400, 30, 4096
        total_boxes = 0
        for i in range(n_jobs_files):
            nb = write_log(plain / f"e{i:02d}.mcap", i, frames, boxes, route=i)
            if i < n_files:
                total_boxes += nb
                write_log(heavy / f"e{i:02d}.mcap", i, frames, boxes, lidar_points=points, route=i)
        pf = sorted(plain.glob("*.mcap"))[:n_files]
        hf = sorted(heavy.glob("*.mcap"))
        mb = sum(f.stat().st_size for f in pf) / 1e6
        mb_l = sum(f.stat().st_size for f in hf) / 1e6
        print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
        print(f"logs: {n_files} x {frames} frames x {boxes} GT + {boxes} det + {boxes // 2} tracks per frame "
              f"= {total_boxes:,} boxes, {mb:.1f} MB ({mb_l:.1f} MB with {points}-point LiDAR per frame)")

        lim = best(lambda: limit_seconds(pf))
        k = [0]

        def run(files: list[Path]) -> float:
            k[0] += 1
            return ingest_seconds(files, tmp / f"s{k[0]}")

        ing = best(lambda: run(pf))
        ing_l = best(lambda: run(hf))
        print(f"limit (mcap iter_messages + orjson, box topics): {lim:.3f} s = {mb / lim:.1f} MB/s, "
              f"{total_boxes / lim / 1e6:.3f} M boxes/s")
        print(f"ingest, one core: {ing:.3f} s = {mb / ing:.1f} MB/s, {total_boxes / ing / 1e6:.3f} M boxes/s "
              f"-> {lim / ing * 100:.0f} % of the limit (target >= 70 %)")
        dec = best(lambda: decoded_limit_seconds(pf))
        print(f"for reference, the same read decoded into numpy columns: {dec:.3f} s = "
              f"{total_boxes / dec / 1e6:.3f} M boxes/s -> ingest at {dec / ing * 100:.0f} % of it "
              f"(the issue quotes orjson decoding at 0.48 M boxes/s and the whole path at about 0.5 M)")
        steps = breakdown_ms(pf, tmp / "breakdown")
        oj = steps.pop("orjson box topics")
        alone = steps.pop("parse alone")
        print(f"per log: limit {lim / n_files * 1e3:.1f} ms = orjson of the box topics {oj:.1f} + mcap iteration "
              f"{lim / n_files * 1e3 - oj:.1f}; ingest {ing / n_files * 1e3:.1f} ms = "
              + ", ".join(f"{k} {v:.1f}" for k, v in steps.items())
              + f" (decode includes parsing every message, simdjson for list topics and orjson for the rest: "
                f"{alone:.1f} ms alone)")
        floor = floor_ms(pf, tmp / "floor")
        total = sum(floor.values())
        print(f"floor: {total:.1f} ms per log inside C libraries alone ("
              + ", ".join(f"{k} {v:.1f}" for k, v in floor.items())
              + f"); with zero Python overhead ingest would reach {lim / n_files * 1e3 / total * 100:.0f} % of "
              f"the limit, and 70 % leaves {lim / n_files * 1e3 / 0.7 - total:.1f} ms per log for everything else "
              f"(ingest spends {ing / n_files * 1e3 - total:.1f})")
        print(f"ingest with LiDAR: {ing_l:.3f} s = {ing_l / ing:.2f}x the no-LiDAR time (target <= 1.3x); "
              f"{mb_l / ing_l:.1f} MB/s of file")

        def jobs(n: int) -> float:
            k[0] += 1
            r = ingest_paths([plain], tmp / f"j{k[0]}", jobs=n)
            return r.seconds

        j1, j2 = best(lambda: jobs(1), 2), best(lambda: jobs(2), 2)
        print(f"ingest_paths over {n_jobs_files} logs: --jobs 1 {j1:.3f} s, --jobs 2 {j2:.3f} s -> speed-up "
              f"{j1 / j2:.2f}x (includes worker start-up; the machine's 2 cores may be shared)")

        one = peak_rss_mb(pf[:1], tmp / "m1")
        many = peak_rss_mb(pf, tmp / "m6")
        print(f"peak RSS: {one:.0f} MB ingesting 1 file, {many:.0f} MB ingesting {len(pf)} files (bounded per file)")

        sim_lidar_ratio(tmp)
        sim_limit_ratio(tmp)

        many_dir = tmp / "many"
        many_dir.mkdir()
        for i in range(500):
            write_log(many_dir / f"e{i:03d}.mcap", i, 3, 2, route=i)
        root = tmp / "many_store"
        first = ingest_paths([many_dir], root, jobs=2)
        t = time.perf_counter()
        again = ingest_paths([many_dir], root, jobs=2)
        rerun = time.perf_counter() - t
        assert again.count("skipped") == 500, again.count("skipped")
        print(f"500 logs: first ingest {first.seconds:.2f} s; re-run over the unchanged directory {rerun:.3f} s "
              "(target < 2 s)")
        print(f"(this process peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
