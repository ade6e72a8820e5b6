"""Same seed -> byte-identical files (whatever the number of processes or the other models); other seed ->
different files. Also covers the optional LiDAR and Foxglove topics."""

from __future__ import annotations

from pathlib import Path

import orjson
import pytest

from loopgap.logs import read_log, validate_file
from loopgap.logs.contract import FOXGLOVE_TOPIC
from loopgap.sim import simulate_study


def _bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*.mcap"))}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("det")
    kw = {
        "models": "pointpillars@36h,centerpoint@72h",
        "routes": 2,
        "route_length_m": 60.0,
        "lidar": True,
        "foxglove": True,
    }
    out = {}
    for name, seed, jobs in (("a", 0, 1), ("b", 0, 2), ("c", 1, 1)):
        simulate_study(base / name, seed=seed, jobs=jobs, **kw)  # type: ignore[arg-type]
        out[name] = base / name
    simulate_study(
        base / "alone", models="centerpoint@72h", routes=2, route_length_m=60.0, lidar=True, foxglove=True, jobs=1
    )
    out["alone"] = base / "alone"
    return out


def test_same_seed_identical_files_across_jobs(runs: dict[str, Path]) -> None:
    a, b = _bytes(runs["a"]), _bytes(runs["b"])
    assert len(a) == 4
    assert a == b


def test_other_seed_different_files(runs: dict[str, Path]) -> None:
    a, c = _bytes(runs["a"]), _bytes(runs["c"])
    assert a.keys() == c.keys()
    assert all(a[k] != c[k] for k in a)


def test_episode_does_not_depend_on_other_models(runs: dict[str, Path]) -> None:
    a, alone = _bytes(runs["a"]), _bytes(runs["alone"])
    for k, v in alone.items():
        assert a[k] == v


def test_lidar_and_foxglove_topics(runs: dict[str, Path]) -> None:
    path = next(runs["a"].rglob("*.mcap"))
    assert validate_file(path).ok
    log = read_log(path, topics=("/lidar/points", FOXGLOVE_TOPIC, "/ground_truth/objects"))
    topics = {m.topic for m in log.messages}
    assert {"/lidar/points", FOXGLOVE_TOPIC} <= topics
    scene = orjson.loads(next(m.data for m in log.messages if m.topic == FOXGLOVE_TOPIC))
    assert [e["id"] for e in scene["entities"]] == ["ground_truth", "detections", "ego"]
    cloud = orjson.loads(next(m.data for m in log.messages if m.topic == "/lidar/points"))
    assert cloud["num_points"] > 1000
