"""Fixture logs for the ingest tests, written with the contract's own EpisodeWriter."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from loopgap.logs import EpisodeMeta, EpisodeWriter


@dataclass(frozen=True)
class Written:
    """What a fixture log holds, so tests can compare row counts and values with it."""

    meta: EpisodeMeta
    frames: int
    n_gt: tuple[int, ...]
    n_det: tuple[int, ...]
    n_tracks: tuple[int, ...]
    n_waypoints: int
    n_events: int
    outcome: bool
    lidar_points: tuple[int, ...]
    det_x: tuple[float, ...]


def write_episode(path: Path, *, model: str = "pointpillars@80h", route_id: int = 3, repetition: int = 0,
                  frames: int = 20, lidar: bool = False, outcome: bool = True, seed: int = 0,
                  max_boxes: int = 6, flush_every_frames: int = 100, points: int = 0,
                  compression: str = "zstd") -> Written:
    """A deterministic episode whose box counts vary per frame (some frames have none)."""
    rng = np.random.default_rng(seed)
    meta = EpisodeMeta(model=model, route_id=route_id, town="Town01", repetition=repetition, hz=10.0,
                       detector=model.split("@")[0], seed=seed)
    n_gt, n_det, n_tr, pts_n, det_x = [], [], [], [], []
    with EpisodeWriter(path, meta, flush_every_frames=flush_every_frames, compression=compression) as w:
        w.write_route(0, route_id=route_id, town="Town01", x_m=[0.0, 100.0, 200.0], y_m=[0.0, 0.0, 10.0],
                      target_speed_mps=[8.0, 8.0, 6.0])
        for k in range(frames):
            w.write_ego(k, x_m=0.8 * k, y_m=0.0, yaw_rad=0.0, speed_mps=8.0, throttle=0.5)
            ng, nd = int(rng.integers(0, max_boxes + 1)), int(rng.integers(0, max_boxes + 1))
            gt = np.column_stack([rng.uniform(-40, 40, (ng, 3)), rng.uniform(0.5, 5, (ng, 3)),
                                  rng.uniform(-3, 3, ng)])
            w.write_ground_truth(k, ids=np.arange(ng), classes=rng.integers(0, 2, ng), boxes=gt,
                                 velocities=rng.normal(size=(ng, 2)))
            det = np.column_stack([rng.uniform(-40, 40, (nd, 3)), rng.uniform(0.5, 5, (nd, 3)),
                                   rng.uniform(-3, 3, nd)])
            vel = rng.normal(size=(nd, 2))
            vel[::2] = np.nan
            w.write_detections(k, classes=rng.integers(0, 2, nd), boxes=det, scores=rng.uniform(0, 1, nd),
                               velocities=vel)
            nt = min(ng, 2)
            w.write_tracks(k, track_ids=np.arange(nt), classes=["car"] * nt, boxes=gt[:nt],
                           velocities=np.zeros((nt, 2)), ages=[k] * nt, hits=[1] * nt)
            w.write_waypoints(k, np.column_stack([np.arange(1, 5) * 2.0, np.zeros(4)]))
            w.write_waypoints(k, np.column_stack([np.arange(1, 5) * 2.0, np.ones(4)]), given="ground_truth")
            if lidar:
                p = points or int(rng.integers(1, 40))
                w.write_lidar(k, rng.normal(size=(p, 4)))
                pts_n.append(p)
            n_gt.append(ng)
            n_det.append(nd)
            n_tr.append(nt)
            det_x.extend(det[:, 0].tolist())
        w.write_event(frames // 2, "collision_vehicle", x_m=4.0, y_m=0.0, actor_id=1, penalty=0.6,
                      description="Agent collided against object with type=vehicle and id=1")
        w.write_event(frames // 2 + 1, "red_light", x_m=5.0, y_m=0.0, penalty=0.7)
        if outcome:
            w.write_outcome(frames - 1, status="Completed", driving_score=42.0, route_completion=100.0,
                            infraction_penalty=0.42, route_length_m=210.0, duration_s=(frames - 1) / 10,
                            collisions_vehicle=1, red_light=1)
    return Written(meta, frames, tuple(n_gt), tuple(n_det), tuple(n_tr), 8 * frames, 2, outcome, tuple(pts_n),
                   tuple(det_x))


@pytest.fixture
def logs_dir(tmp_path: Path) -> tuple[Path, list[Written]]:
    """Three episodes of two models in a nested directory."""
    d = tmp_path / "runs"
    (d / "a").mkdir(parents=True)
    (d / "b" / "deep").mkdir(parents=True)
    written = [
        write_episode(d / "a" / "ep0.mcap", model="pointpillars@80h", route_id=0, seed=1, lidar=True),
        write_episode(d / "a" / "ep1.mcap", model="pointpillars@80h", route_id=1, seed=2),
        write_episode(d / "b" / "deep" / "ep2.mcap", model="centerpoint@36h", route_id=0, seed=3, frames=7),
    ]
    return d, written


@pytest.fixture
def make_episode():  # noqa: ANN201 - returns the writer helper
    """:func:`write_episode`, for tests that need variants."""
    return write_episode
