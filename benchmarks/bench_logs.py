"""Topic-filtered reads of the box topics: a LiDAR log against the same log without LiDAR.

Target (issue 2): reading the box topics of a LiDAR log costs at most 1.3x the same read on the log without
LiDAR. The baseline, measured in the same run, is the same episode written with mcap's plain writer, whose
size-triggered chunks mix every cloud with the boxes.

    python benchmarks/bench_logs.py [--frames 600] [--points 30000] [--objects 25]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from loopgap.logs import EpisodeMeta, EpisodeWriter
from loopgap.logs import contract as c

BOX_TOPICS = ["/ground_truth/objects", "/perception/detections", "/ego/state"]


def _frames(n_frames: int, n_obj: int, n_pts: int, seed: int = 0):  # noqa: ANN202
    rng = np.random.default_rng(seed)
    cloud = rng.normal(scale=20.0, size=(n_pts, 4)).astype(np.float32)
    for k in range(n_frames):
        boxes = np.column_stack([rng.uniform(-50, 50, (n_obj, 3)), rng.uniform(0.5, 5, (n_obj, 3)),
                                 rng.uniform(-3.1, 3.1, n_obj)])
        yield k, boxes, cloud + np.float32(0.01 * k)  # a fresh cloud per frame, as a sensor gives


def write_ours(path: Path, n_frames: int, n_obj: int, n_pts: int, lidar: bool) -> None:
    with EpisodeWriter(path, EpisodeMeta(model="bench@1", route_id=0, town="T")) as w:
        w.write_route(0, route_id=0, town="T", x_m=[0, 1000], y_m=[0, 0], target_speed_mps=[8, 8])
        for k, boxes, cloud in _frames(n_frames, n_obj, n_pts):
            w.write_ego(k, x_m=0.8 * k, y_m=0, yaw_rad=0, speed_mps=8)
            w.write_ground_truth(k, ids=np.arange(n_obj), classes=np.zeros(n_obj, int), boxes=boxes,
                                 velocities=np.zeros((n_obj, 2)))
            w.write_detections(k, classes=np.zeros(n_obj, int), boxes=boxes, scores=np.full(n_obj, 0.5))
            if lidar:
                w.write_lidar(k, cloud)


def write_plain(path: Path, n_frames: int, n_obj: int, n_pts: int) -> None:
    """The same episode through mcap's plain writer (size-triggered 1 MiB chunks), the naive layout."""
    src = Path(tempfile.mkdtemp()) / "tmp.mcap"
    write_ours(src, n_frames, n_obj, n_pts, lidar=True)
    with open(src, "rb") as f, open(path, "wb") as out:
        reader = make_reader(f)
        w = Writer(out)
        w.start()
        ids: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, c.MESSAGE_ENCODING, sid)
            w.add_message(ids[channel.topic], message.log_time, message.data, message.publish_time)
        w.finish()


def read_boxes(path: Path, repeat: int = 3) -> tuple[float, int]:
    best = float("inf")
    count = 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        with open(path, "rb") as f:
            count = sum(1 for _ in make_reader(f).iter_messages(topics=BOX_TOPICS))
        best = min(best, time.perf_counter() - t0)
    return best, count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--points", type=int, default=30000)
    ap.add_argument("--objects", type=int, default=25)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    no_lidar, lidar, plain = tmp / "no_lidar.mcap", tmp / "lidar.mcap", tmp / "plain.mcap"
    t0 = time.perf_counter()
    write_ours(no_lidar, args.frames, args.objects, args.points, lidar=False)
    t_write = time.perf_counter() - t0
    write_ours(lidar, args.frames, args.objects, args.points, lidar=True)
    write_plain(plain, args.frames, args.objects, args.points)
    base, n = read_boxes(no_lidar)
    ours, n2 = read_boxes(lidar)
    naive, n3 = read_boxes(plain)
    assert n == n2 == n3
    mb = {p.name: p.stat().st_size / 1e6 for p in (no_lidar, lidar, plain)}
    print(f"episode: {args.frames} frames x {args.objects} objects, clouds of {args.points} points")
    print(f"writer (no LiDAR): {args.frames / t_write:,.0f} frames/s")
    print(f"box-topic read, log without LiDAR ({mb['no_lidar.mcap']:.1f} MB): {base * 1e3:8.1f} ms  (baseline)")
    print(f"box-topic read, EpisodeWriter LiDAR log ({mb['lidar.mcap']:.1f} MB): {ours * 1e3:8.1f} ms  "
          f"ratio {ours / base:.2f}x  (target <= 1.3x)")
    print(f"box-topic read, plain mcap writer LiDAR log ({mb['plain.mcap']:.1f} MB): {naive * 1e3:8.1f} ms  "
          f"ratio {naive / base:.2f}x")
    print(f"RESULT lidar_read_ratio={ours / base:.3f} plain_writer_ratio={naive / base:.3f}")


if __name__ == "__main__":
    main()
