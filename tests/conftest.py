"""Fixtures shared by more than one test package, and the one builder of test episode logs.

Every test log is written by :func:`write_log` through the contract's own ``EpisodeWriter``: a scene is a
sequence of :class:`Frame` records (the keyword arguments of each writer call), so a change of the writer's
API is made here once. :func:`write_episode` is the general-purpose scene (seeded random boxes, some frames
empty); packages whose tests need a particular scene (the golden sample of ``tests/logs``, the five-model
study of ``tests/pipeline``) build its frames and write them with :func:`write_log` (fixture ``write_log``).
Helpers are fixtures, since the project imports test modules by path (``--import-mode=importlib``).
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from loopgap.logs import EpisodeMeta, EpisodeWriter

#: Capabilities that let root ignore permission bits; dropped so that root meets them as any user does.
_OVERRIDES = "-dac_override,-dac_read_search,-fowner"
_SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture
def deny_listing(monkeypatch: pytest.MonkeyPatch) -> Callable[[Path], None]:
    """``deny_listing(d)``: listing ``d`` fails with EACCES from then on, as for a directory without read
    permission (the tests run as root, which ignores permissions)."""
    scandir = os.scandir

    def deny(locked: Path) -> None:
        def guarded(path: Any = ".") -> Any:
            if isinstance(path, str | os.PathLike) and Path(path) == locked:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
            return scandir(path)

        monkeypatch.setattr(os, "scandir", guarded)

    return deny


@pytest.fixture(scope="session")
def unprivileged_cli() -> Callable[..., subprocess.CompletedProcess[str]]:
    """``unprivileged_cli(*args, cwd=None)``: the real CLI in a fresh process that meets permission bits.

    The tests run as root, which reads and writes whatever the bits say; as root the CLI therefore runs under
    ``setpriv`` (util-linux, essential on Debian) without the capabilities that override them (and without
    the one that would let it chmod a file back). Output is 200 columns wide so that lines are not wrapped.
    """
    prefix: list[str] = []
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.fail("running as root: setpriv (util-linux) is needed to drop root's permission override")
        prefix = ["setpriv", "--bounding-set", _OVERRIDES, "--inh-caps", _OVERRIDES]

    def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "PYTHONPATH": str(_SRC), "COLUMNS": "200"}
        env.pop("LOOPGAP_STORE", None)
        return subprocess.run([*prefix, sys.executable, "-m", "loopgap", *args], capture_output=True, text=True,
                              cwd=cwd, env=env, timeout=300, check=False)

    return run


# --- test episode logs ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    """One frame of a test log: the keyword arguments of each ``EpisodeWriter`` call (None: topic not written).

    Attributes:
        ego: ``write_ego``.
        ground_truth: ``write_ground_truth``.
        detections: ``write_detections``.
        tracks: ``write_tracks``.
        waypoints: ``(given, (N, 2) points)`` for each ``write_waypoints``, in the order written.
        lidar: ``(P, 4)`` points for ``write_lidar``.
    """

    ego: Mapping[str, Any]
    ground_truth: Mapping[str, Any]
    detections: Mapping[str, Any] | None = None
    tracks: Mapping[str, Any] | None = None
    waypoints: tuple[tuple[str, Any], ...] = ()
    lidar: Any = None


def write_log(path: Path | Any, meta: EpisodeMeta, frames: Iterable[Frame | Mapping[str, Any]], *,
              route: Mapping[str, Any],
              events: Iterable[Mapping[str, Any]] = (), outcome: Mapping[str, Any] | None = None,
              flush_every_frames: int = 100, compression: str = "zstd") -> None:
    """Write an episode: the route at frame 0, each frame's topics, then the events and the outcome.

    Args:
        path: File path or binary stream.
        meta: The episode's identity.
        frames: The frames, numbered from 0 (consumed once, in order): :class:`Frame` records, or mappings of
            its fields (a package's conftest cannot import this module, so it yields dicts).
        route: ``write_route`` arguments.
        events: ``write_event`` arguments, each with its ``frame`` and ``type``.
        outcome: ``write_outcome`` arguments with its ``frame``; None writes none (an episode cut short).
        flush_every_frames: The writer's chunking.
        compression: The writer's chunk compression.
    """
    with EpisodeWriter(path, meta, flush_every_frames=flush_every_frames, compression=compression) as w:
        w.write_route(0, **route)
        for k, item in enumerate(frames):
            f = item if isinstance(item, Frame) else Frame(**item)
            w.write_ego(k, **f.ego)
            w.write_ground_truth(k, **f.ground_truth)
            if f.detections is not None:
                w.write_detections(k, **f.detections)
            if f.tracks is not None:
                w.write_tracks(k, **f.tracks)
            for given, xy in f.waypoints:
                w.write_waypoints(k, xy, given=given)
            if f.lidar is not None:
                w.write_lidar(k, f.lidar)
        for e in events:
            w.write_event(e["frame"], e["type"], **{k: v for k, v in e.items() if k not in ("frame", "type")})
        if outcome is not None:
            w.write_outcome(outcome["frame"], **{k: v for k, v in outcome.items() if k != "frame"})


@dataclass(frozen=True)
class Written:
    """What a log of :func:`write_episode` holds, so tests can compare row counts and values with it."""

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


@dataclass
class _Counts:
    n_gt: list[int] = field(default_factory=list)
    n_det: list[int] = field(default_factory=list)
    n_tracks: list[int] = field(default_factory=list)
    lidar_points: list[int] = field(default_factory=list)
    det_x: list[float] = field(default_factory=list)


def _random_frames(rng: np.random.Generator, frames: int, max_boxes: int, lidar: bool, points: int,
                   counts: _Counts) -> Iterable[Frame]:
    for k in range(frames):
        ng, nd = int(rng.integers(0, max_boxes + 1)), int(rng.integers(0, max_boxes + 1))
        gt = np.column_stack([rng.uniform(-40, 40, (ng, 3)), rng.uniform(0.5, 5, (ng, 3)), rng.uniform(-3, 3, ng)])
        gt_classes = rng.integers(0, 2, ng)
        ground_truth = {"ids": np.arange(ng), "classes": gt_classes, "boxes": gt,
                        "velocities": rng.normal(size=(ng, 2))}
        det = np.column_stack([rng.uniform(-40, 40, (nd, 3)), rng.uniform(0.5, 5, (nd, 3)), rng.uniform(-3, 3, nd)])
        vel = rng.normal(size=(nd, 2))
        vel[::2] = np.nan
        det_classes = rng.integers(0, 2, nd)
        detections = {"classes": det_classes, "boxes": det, "scores": rng.uniform(0, 1, nd), "velocities": vel}
        nt = min(ng, 2)
        tracks = {"track_ids": np.arange(nt), "classes": ["car"] * nt, "boxes": gt[:nt],
                  "velocities": np.zeros((nt, 2)), "ages": [k] * nt, "hits": [1] * nt}
        cloud = None
        if lidar:
            p = points or int(rng.integers(1, 40))
            cloud = rng.normal(size=(p, 4))
            counts.lidar_points.append(p)
        counts.n_gt.append(ng)
        counts.n_det.append(nd)
        counts.n_tracks.append(nt)
        counts.det_x.extend(det[:, 0].tolist())
        yield Frame(ego={"x_m": 0.8 * k, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 8.0, "throttle": 0.5},
                    ground_truth=ground_truth, detections=detections, tracks=tracks,
                    waypoints=(("perception", np.column_stack([np.arange(1, 5) * 2.0, np.zeros(4)])),
                               ("ground_truth", np.column_stack([np.arange(1, 5) * 2.0, np.ones(4)]))),
                    lidar=cloud)


def write_episode(path: Path, *, model: str = "pointpillars@80h", route_id: int = 3, repetition: int = 0,
                  frames: int = 20, lidar: bool = False, outcome: bool = True, seed: int = 0,
                  max_boxes: int = 6, flush_every_frames: int = 100, points: int = 0,
                  compression: str = "zstd", driving_score: float = 42.0) -> Written:
    """A deterministic episode of every topic (LiDAR optional) whose box counts vary per frame (some have none).

    Args:
        path: The log.
        model: Its model (the detector is the part before ``@``).
        route_id: Its route.
        repetition: Its repetition.
        frames: Frames written.
        lidar: Write a point cloud per frame (``points`` points, or 1..39 at random).
        outcome: Write the outcome message (two events are always written).
        seed: Seed of every random draw (the same arguments give the same bytes).
        max_boxes: Most ground-truth boxes and detections in a frame.
        flush_every_frames: The writer's chunking.
        points: Points per cloud (0: random).
        compression: The writer's chunk compression.
        driving_score: The outcome's driving score.
    """
    rng = np.random.default_rng(seed)
    meta = EpisodeMeta(model=model, route_id=route_id, town="Town01", repetition=repetition, hz=10.0,
                       detector=model.split("@")[0], seed=seed)
    counts = _Counts()
    events = [{"frame": frames // 2, "type": "collision_vehicle", "x_m": 4.0, "y_m": 0.0, "actor_id": 1,
               "penalty": 0.6, "description": "Agent collided against object with type=vehicle and id=1"},
              {"frame": frames // 2 + 1, "type": "red_light", "x_m": 5.0, "y_m": 0.0, "penalty": 0.7}]
    result = {"frame": frames - 1, "status": "Completed", "driving_score": driving_score,
              "route_completion": 100.0, "infraction_penalty": 0.42, "route_length_m": 210.0,
              "duration_s": (frames - 1) / 10, "collisions_vehicle": 1, "red_light": 1}
    write_log(path, meta, _random_frames(rng, frames, max_boxes, lidar, points, counts),
              route={"route_id": route_id, "town": "Town01", "x_m": [0.0, 100.0, 200.0], "y_m": [0.0, 0.0, 10.0],
                     "target_speed_mps": [8.0, 8.0, 6.0]},
              events=events, outcome=result if outcome else None, flush_every_frames=flush_every_frames,
              compression=compression)
    return Written(meta, frames, tuple(counts.n_gt), tuple(counts.n_det), tuple(counts.n_tracks), 8 * frames, 2,
                   outcome, tuple(counts.lidar_points), tuple(counts.det_x))


@pytest.fixture(scope="session")
def make_episode() -> Callable[..., Written]:
    """:func:`write_episode`: a seeded episode log of every topic, for tests that need one or variants."""
    return write_episode


@pytest.fixture(scope="session", name="write_log")
def write_log_fixture() -> Callable[..., None]:
    """:func:`write_log`: the one writer of test logs, for a package's own scene."""
    return write_log


@pytest.fixture(scope="session")
def simulated_logs(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``simulated_logs(**simulate_study_kwargs)``: the logs of that simulated study, read-only.

    Each distinct study is simulated once per session, whichever pytest-xdist worker asks first (the others
    wait on its lock and reuse it): packages that need the same small study (tests/batch, tests/test_executors)
    shared none before, and simulating is most of what they cost. Tests that add files need a copy.
    """
    import hashlib
    import json

    from filelock import FileLock

    from loopgap.sim import simulate_study

    # Above each worker's own base directory: the one folder every worker of this session sees.
    base = tmp_path_factory.getbasetemp()
    shared = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "simulated"
    shared.mkdir(parents=True, exist_ok=True)

    def get(**kwargs: Any) -> Path:
        key = hashlib.sha256(json.dumps(kwargs, sort_keys=True, default=str).encode()).hexdigest()[:16]
        out = shared / key
        with FileLock(str(shared / f"{key}.lock")):
            if not (out / ".complete").is_file():
                shutil.rmtree(out, ignore_errors=True)
                simulate_study(out / "logs", **{"jobs": 1, **kwargs})
                (out / ".complete").touch()
        return out / "logs"

    return get


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Files with a ``long`` test first, each file's tests kept together (module fixtures are built once per
    file and worker). pytest-xdist hands tests out in this order; a minute-long test collected late ran alone
    at the end while the other worker idled (2,075 tests: 737 s of wall time for 572 s of CPU per core)."""
    long_files = {item.path for item in items if item.get_closest_marker("long") is not None}
    items.sort(key=lambda item: item.path not in long_files)  # stable: the order within each group stays


# --- the fuzz suite's totals (tests/fuzz/conftest.py counts them) -------------------------------------------

#: The size and the totals by test from pytest-xdist workers, as each worker goes down (controller side).
_FUZZ_FROM_WORKERS: dict[str, Any] = {}


def pytest_testnodedown(node: Any, error: object) -> None:
    theirs = getattr(node, "workeroutput", {}).get("loopgap_fuzz_totals")
    if theirs is None:
        return
    _FUZZ_FROM_WORKERS["size"] = theirs["size"]
    for test, counts in theirs["by_test"].items():
        mine = _FUZZ_FROM_WORKERS.setdefault("by_test", {}).setdefault(test, {})
        for k, v in counts.items():
            mine[k] = mine.get(k, 0) + v


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter, config: pytest.Config) -> None:
    """Print the fuzz suite's totals (and write them to LOOPGAP_FUZZ_REPORT), in one process or from workers."""
    import orjson

    totals: dict[str, Any] = getattr(config, "loopgap_fuzz_totals", None) or _FUZZ_FROM_WORKERS
    if not totals:
        return
    size, by_test = totals["size"], totals["by_test"]
    terminalreporter.section(f"loopgap fuzz totals ({size} size)")
    grand: dict[str, int] = {}
    for test, c in sorted(by_test.items()):
        for k, v in c.items():
            grand[k] = grand.get(k, 0) + v
        terminalreporter.write_line(f"{test}: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    terminalreporter.write_line("all: " + ", ".join(f"{k} {v}" for k, v in sorted(grand.items())))
    out = os.environ.get("LOOPGAP_FUZZ_REPORT")
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_bytes(orjson.dumps({"size": size, "all": grand, "by_test": by_test},
                                           option=orjson.OPT_INDENT_2))
