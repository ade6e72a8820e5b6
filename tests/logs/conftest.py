"""Fixtures for the log-contract tests: a small, fully populated episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from loopgap.logs import EpisodeMeta, EpisodeWriter


def write_sample_episode(path: Path | object, *, frames: int = 12, lidar: bool = True, outcome: bool = True,
                         flush_every_frames: int = 100) -> EpisodeMeta:
    """Write a deterministic episode that uses every topic of the contract."""
    meta = EpisodeMeta(model="pointpillars@80h", route_id=3, town="Town01", hz=10.0, detector="pointpillars",
                       seed=7)
    with EpisodeWriter(path, meta, flush_every_frames=flush_every_frames) as w:  # type: ignore[arg-type]
        w.write_route(0, route_id=3, town="Town01", x_m=[0.0, 100.0, 200.0], y_m=[0.0, 0.0, 50.0],
                      target_speed_mps=[8.0, 8.0, 6.0])
        for k in range(frames):
            w.write_ego(k, x_m=0.8 * k, y_m=0.0, yaw_rad=0.0, speed_mps=8.0, throttle=0.5)
            boxes = np.array([[10.0 - 0.25 * k, 2.0, 0.8, 4.5, 1.9, 1.6, 0.125],
                              [20.0, -3.0, 0.9, 0.75, 0.5, 1.75, -3.0]])
            w.write_ground_truth(k, ids=[1, 2], classes=["car", "pedestrian"], boxes=boxes,
                                 velocities=[[1.0, 0.0], [0.0, 1.25]])
            w.write_detections(k, classes=["car", "car"], boxes=boxes + 0.125, scores=[0.875, 0.5],
                               velocities=[[1.0, 0.0], [np.nan, np.nan]])
            w.write_tracks(k, track_ids=[5], classes=["car"], boxes=boxes[:1], velocities=[[1.0, 0.0]],
                           ages=[k], hits=[min(k, 4)])
            plan = np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.25]])
            w.write_waypoints(k, plan)
            w.write_waypoints(k, plan + 0.5, given="ground_truth")
            if lidar:
                pts = np.stack([np.arange(8.0), np.zeros(8), np.full(8, 0.5), np.linspace(0, 1, 8)], axis=1) + k
                w.write_lidar(k, pts)
        w.write_event(5, "collision_vehicle", x_m=4.0, y_m=0.0, actor_id=1, penalty=0.6,
                      description="Agent collided against object with type=vehicle and id=1")
        if outcome:
            w.write_outcome(frames - 1, status="Completed", driving_score=60.0, route_completion=100.0,
                            infraction_penalty=0.6, route_length_m=261.8, duration_s=(frames - 1) / 10,
                            collisions_vehicle=1)
    return meta


@pytest.fixture
def episode_factory():  # noqa: ANN201 - returns the writer helper
    """The sample-episode writer, for tests that need variants."""
    return write_sample_episode


@pytest.fixture
def sample_log(tmp_path: Path) -> Path:
    path = tmp_path / "episode.mcap"
    write_sample_episode(path)
    return path
