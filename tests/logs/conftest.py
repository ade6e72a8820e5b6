"""Fixtures for the log-contract tests: a small, fully populated episode of fixed values (the golden file's).

Written by the shared writer (``write_log``, tests/conftest.py); the values are fixed, not random, so that
``tests/data/golden_episode.*`` can pin the writer's bytes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from loopgap.logs import EpisodeMeta

#: The sample episode's identity.
META = EpisodeMeta(model="pointpillars@80h", route_id=3, town="Town01", hz=10.0, detector="pointpillars", seed=7)


def sample_frames(frames: int, lidar: bool) -> Iterator[dict[str, Any]]:
    """The sample's frames (``Frame`` fields): a car closing in and a pedestrian, two detections (one without
    velocity), one track, both plans and an optional small cloud."""
    for k in range(frames):
        boxes = np.array([[10.0 - 0.25 * k, 2.0, 0.8, 4.5, 1.9, 1.6, 0.125],
                          [20.0, -3.0, 0.9, 0.75, 0.5, 1.75, -3.0]])
        plan = np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.25]])
        pts = np.stack([np.arange(8.0), np.zeros(8), np.full(8, 0.5), np.linspace(0, 1, 8)], axis=1) + k
        yield {"ego": {"x_m": 0.8 * k, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 8.0, "throttle": 0.5},
               "ground_truth": {"ids": [1, 2], "classes": ["car", "pedestrian"], "boxes": boxes,
                                "velocities": [[1.0, 0.0], [0.0, 1.25]]},
               "detections": {"classes": ["car", "car"], "boxes": boxes + 0.125, "scores": [0.875, 0.5],
                              "velocities": [[1.0, 0.0], [np.nan, np.nan]]},
               "tracks": {"track_ids": [5], "classes": ["car"], "boxes": boxes[:1], "velocities": [[1.0, 0.0]],
                          "ages": [k], "hits": [min(k, 4)]},
               "waypoints": (("perception", plan), ("ground_truth", plan + 0.5)),
               "lidar": pts if lidar else None}


@pytest.fixture(scope="session")
def episode_factory(write_log: Callable[..., None]) -> Callable[..., EpisodeMeta]:
    """``episode_factory(path, *, frames=12, lidar=True, outcome=True, flush_every_frames=100)``: write the
    sample episode (every topic of the contract) and return its identity."""

    def write(path: Path | Any, *, frames: int = 12, lidar: bool = True, outcome: bool = True,
              flush_every_frames: int = 100) -> EpisodeMeta:
        write_log(path, META, sample_frames(frames, lidar),
                  route={"route_id": 3, "town": "Town01", "x_m": [0.0, 100.0, 200.0], "y_m": [0.0, 0.0, 50.0],
                         "target_speed_mps": [8.0, 8.0, 6.0]},
                  events=[{"frame": 5, "type": "collision_vehicle", "x_m": 4.0, "y_m": 0.0, "actor_id": 1,
                           "penalty": 0.6,
                           "description": "Agent collided against object with type=vehicle and id=1"}],
                  outcome={"frame": frames - 1, "status": "Completed", "driving_score": 60.0,
                           "route_completion": 100.0, "infraction_penalty": 0.6, "route_length_m": 261.8,
                           "duration_s": (frames - 1) / 10, "collisions_vehicle": 1} if outcome else None,
                  flush_every_frames=flush_every_frames)
        return META

    return write


@pytest.fixture
def sample_log(tmp_path: Path, episode_factory: Callable[..., EpisodeMeta]) -> Path:
    path = tmp_path / "episode.mcap"
    episode_factory(path)
    return path
