"""A small synthetic study store for the pipeline tests: logs written by the shared writer (``write_log``,
tests/conftest.py), then ingested.

Five models of decreasing quality drive the same three routes (the same ground truth per route). A model's
detections are the ground truth with centre noise growing with its index, plus misses; its driving score
falls with its index, with a per-route wobble, so that the offline metrics and the outcomes correlate
without being identical. Plans given perception deviate from the ground-truth plans by the model's noise.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from loopgap.config import AppConfig, CorrelateConfig
from loopgap.ingest import ingest_paths
from loopgap.logs import EpisodeMeta
from loopgap.pipeline.runner import RecomputeReport, recompute

MODELS = ("m0@72h", "m1@72h", "m2@72h", "m3@72h", "m4@72h")
ROUTES = (0, 1, 2)
FRAMES = 20


def _ground_truth(route: int, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1000 * route + frame)
    n = 8
    xy = rng.uniform(-45, 45, (n, 2))
    size = np.where(np.arange(n)[:, None] % 3 == 0, [0.7, 0.7, 1.8], [4.5, 1.9, 1.6])
    yaw = rng.uniform(-3.0, 3.0, n)
    boxes = np.column_stack([xy, np.full(n, 0.8), size, yaw])
    classes = np.where(np.arange(n) % 3 == 0, "pedestrian", "car")
    return np.arange(n), classes, boxes, rng.normal(0, 2, (n, 2))


def _study_frames(model_idx: int, route: int) -> Iterator[dict[str, Any]]:
    """A model's frames on a route (``Frame`` fields of tests/conftest.py): ground truth, then its noisy,
    lossy detections, and both plans."""
    rng = np.random.default_rng(7919 * model_idx + route)
    noise = 0.05 + 0.25 * model_idx
    for k in range(FRAMES):
        ids, classes, boxes, vel = _ground_truth(route, k)
        keep = rng.random(len(ids)) > 0.1 * model_idx
        det = boxes[keep].copy()
        n_det = int(keep.sum())
        det[:, :2] += rng.normal(0, noise, (n_det, 2))
        det[:, 3:6] *= 1.0 + np.abs(rng.normal(0, 0.02 * model_idx + 0.005, (n_det, 3)))
        det[:, 6] = (det[:, 6] + rng.normal(0, 0.05 * model_idx + 0.01, n_det) + np.pi) % (2 * np.pi) - np.pi
        dvel = vel[keep] + rng.normal(0, 0.2 * model_idx + 0.05, (n_det, 2))
        scores = np.clip(0.9 - 0.1 * rng.random(n_det) - 0.05 * model_idx, 0.05, 1.0)
        plan_gt = np.column_stack([np.arange(1, 5) * 2.0, np.zeros(4)])
        yield {"ego": {"x_m": 0.5 * k, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 5.0},
               "ground_truth": {"ids": ids, "classes": classes, "boxes": boxes, "velocities": vel},
               "detections": {"classes": classes[keep], "boxes": det, "scores": scores, "velocities": dvel},
               "waypoints": (("ground_truth", plan_gt), ("perception", plan_gt + [noise * (k % 3), 0.0]))}


def study_episode(write_log: Callable[..., None]) -> Callable[..., None]:
    """``write(path, model_idx, route, *, outcome=True)``: one episode of the study, by the shared writer."""

    def write(path: Path, model_idx: int, route: int, *, outcome: bool = True) -> None:
        model = MODELS[model_idx]
        meta = EpisodeMeta(model=model, route_id=route, town=f"Town0{route % 6 + 1}", hz=10.0,
                           detector=model.split("@")[0], seed=route)
        rc = 100.0 - 5.0 * ((model_idx + 2 * route) % 4)
        ds = float(np.clip(95 - 12 * model_idx + 4 * ((route + model_idx) % 3), 0, rc))
        collisions = model_idx // 2 + (route == 1 and model_idx > 2)
        write_log(path, meta, _study_frames(model_idx, route),
                  route={"route_id": route, "town": meta.town, "x_m": [0.0, 50.0, 100.0], "y_m": [0.0, 0.0, 0.0],
                         "target_speed_mps": [8.0, 8.0, 8.0]},
                  outcome={"frame": FRAMES - 1, "status": "Completed", "driving_score": ds, "route_completion": rc,
                           "infraction_penalty": ds / rc, "route_length_m": 100.0, "duration_s": 1.9,
                           "collisions_vehicle": int(collisions)} if outcome else None)

    return write


@pytest.fixture(scope="session")
def study_logs(tmp_path_factory: pytest.TempPathFactory, write_study_episode: Callable[..., None]) -> Path:
    root = tmp_path_factory.mktemp("study_logs")
    for i, model in enumerate(MODELS):
        (root / model).mkdir()
        for route in ROUTES:
            write_study_episode(root / model / f"route{route:02d}_rep0.mcap", i, route)
    return root


#: The pipeline tests' configuration: the study's, with fewer bootstrap resamples to keep the suite fast.
TEST_CFG = AppConfig(correlate=CorrelateConfig(n_resamples=200))


@pytest.fixture(scope="session")
def pipeline_cfg() -> AppConfig:
    return TEST_CFG


@pytest.fixture(scope="session")
def _ingested(study_logs: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    store = tmp_path_factory.mktemp("ingested") / "store"
    report = ingest_paths([study_logs], store, jobs=1)
    assert report.quarantined == 0
    return store


@pytest.fixture
def study_store(_ingested: Path, tmp_path: Path) -> Path:
    """A private copy of the ingested study (not yet recomputed), for tests that write to it."""
    return Path(shutil.copytree(_ingested, tmp_path / "store"))


@pytest.fixture(scope="session")
def recomputed(_ingested: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, RecomputeReport]:
    """The study, ingested and recomputed once for the session; tests must only read it."""
    store = Path(shutil.copytree(_ingested, tmp_path_factory.mktemp("recomputed") / "store"))
    return store, recompute(store, TEST_CFG)


@pytest.fixture(scope="session")
def write_study_episode(write_log: Callable[..., None]) -> Callable[..., None]:
    """``write(path, model_idx, route, *, outcome=True)``: one episode of the study, for tests that add some."""
    return study_episode(write_log)
