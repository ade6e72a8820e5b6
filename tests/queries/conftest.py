"""A small store written table by table, for the named queries' tests.

Every table a named query reads is written from seeded random numbers with the store's own writer
(``write_table``). The fixture hands back the rows exactly as written (polars frames), so a test derives the
expected result from them by another route than the query's SQL; where the SQL has to take a shortcut (the
``matches`` table has no box coordinates), the test uses what the fixture knows (the detection's row index).

Shape: models ``a@1`` and ``b@2``, routes 0-2, one repetition each except ``a@1`` route 2 (two); 40 frames at
10 Hz; four ground-truth objects (ids 0-2 cars, 3 a pedestrian); a detection for most of them and two false
positives per frame; collisions in most episodes; outcomes from the logs plus two leaderboard runs of
``b@2`` route 1 (the newer one counts).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pytest

from loopgap.store import TABLES, write_table

MODELS = ("a@1", "b@2")
EPISODES = (("a@1", 0, 0), ("a@1", 1, 0), ("a@1", 2, 0), ("a@1", 2, 1), ("b@2", 0, 0), ("b@2", 1, 0),
            ("b@2", 2, 0))
#: Route ids by the index EPISODES uses: names whose natural order (2, 9, 10) is not their text order, so
#: that every query's ORDER BY route_key(route_id) is checked against route_order() in the tests.
ROUTES = ("RouteScenario_2", "RouteScenario_10", "RouteScenario_9")
HZ = 10.0
N_FRAMES = 40
START_NS = 1_000_000_000
N_GT = 4
BINS = (("0-20m", 0.0, 20.0), ("20-40m", 20.0, 40.0))
MAX_RANGE_M = 40.0
HEADLINE = ("AP", "AOS", "ID-AP", "nuScenes-AP", "NDS", "ID-NDS", "ATE", "ASE", "AOE", "AVE")


@dataclass(frozen=True, kw_only=True)
class Fixture:
    """The store and what was written into it, per table."""

    root: Path
    tables: dict[str, pl.DataFrame]


def _ts(frame: int) -> int:
    return START_NS + frame * 100_000_000


def _episode(rng: np.random.Generator, model: str, route: int, rep: int, eid: str,
             bev_rng: np.random.Generator) -> dict[str, list[dict]]:
    rows: dict[str, list[dict]] = {t: [] for t in ("frames", "ground_truth", "detections", "matches", "tracks",
                                                    "events")}
    base = {"episode_id": eid, "model": model, "route_id": ROUTES[route]}
    speed = rng.uniform(0.0, 10.0, N_FRAMES)
    speed[rng.random(N_FRAMES) < 0.2] = 0.3  # some braking at a standstill
    brake = rng.choice([0.0, 0.3, 0.6, 1.0], N_FRAMES)
    det_row = 0
    gt_row = 0
    for f in range(N_FRAMES):
        rows["frames"].append({**base, "frame_idx": f, "timestamp_ns": _ts(f), "speed_mps": speed[f],
                               "brake": brake[f], "steer": 0.0, "throttle": 0.0, "n_ground_truth": N_GT,
                               "n_detections": 0, "n_tracks": 0})
        gts = []
        for gid in range(N_GT):
            x, y = rng.uniform(-45, 45), rng.uniform(-25, 25)
            cls = "pedestrian" if gid == 3 else "car"
            gts.append((gid, cls, x, y, gt_row))
            rows["ground_truth"].append({**base, "frame_idx": f, "timestamp_ns": _ts(f), "id": gid, "class": cls,
                                         "x_m": x, "y_m": y, "z_m": 0.0, "length_m": 4.0, "width_m": 2.0,
                                         "height_m": 1.5, "yaw_rad": 0.0, "vx_mps": 0.0, "vy_mps": 0.0})
            gt_row += 1
        dets = []  # (row, class, x, y, score, gt_id or None)
        for gid, cls, x, y, _ in gts:
            if rng.random() < 0.7:
                dets.append((det_row, cls, x + rng.normal(0, 0.3), y + rng.normal(0, 0.3), rng.uniform(0.3, 1), gid))
                det_row += 1
        for _ in range(2):  # false positives, half of them in front of the ego, near its axis
            near = rng.random() < 0.5
            x = rng.uniform(0.5, 35) if near else rng.uniform(-45, 45)
            y = rng.uniform(-2.5, 2.5) if near else rng.uniform(-25, 25)
            dets.append((det_row, str(rng.choice(["car", "pedestrian"])), x, y, rng.uniform(0.05, 0.6), None))
            det_row += 1
        for _, cls, x, y, score, _ in dets:
            rows["detections"].append({**base, "frame_idx": f, "timestamp_ns": _ts(f), "class": cls, "x_m": x,
                                       "y_m": y, "z_m": 0.0, "length_m": 4.0, "width_m": 2.0, "height_m": 1.5,
                                       "yaw_rad": 0.0, "score": score})
        for protocol in ("kitti", "kitti_bev", "nuscenes"):
            # kitti's stricter overlap misses some of what nuscenes' centre distance finds, BEV less than 3D.
            # kitti_bev draws from a generator of its own, so the other protocols' rows are as they were.
            r = bev_rng if protocol == "kitti_bev" else rng
            p_found = {"kitti": 0.8, "kitti_bev": 0.9, "nuscenes": 1.0}[protocol]
            found = {gid for *_, gid in dets if gid is not None and (p_found == 1.0 or r.random() < p_found)}
            for bin_name, lo, hi in (("all", 0.0, MAX_RANGE_M), *BINS):
                common = {**base, "protocol": protocol, "distance_bin": bin_name, "frame_idx": f,
                          "weight": 1.0, "config_hash": "c"}
                for gid, cls, x, y, row in gts:
                    d = float(np.hypot(x, y))
                    if lo <= d < hi:
                        rows["matches"].append({**common, "side": "ground_truth", "row_idx": row, "class": cls,
                                                "gt_id": gid, "tp": gid in found, "dist_m": d})
                for row, cls, x, y, score, gid in dets:
                    d = float(np.hypot(x, y))
                    if lo <= d < hi:
                        tp = gid in found
                        rows["matches"].append({
                            **common, "side": "detection", "row_idx": row, "class": cls,
                            "gt_id": gid if tp else None, "tp": tp, "score": score, "dist_m": d,
                            "iou": r.uniform(0.5, 0.9) if tp and protocol != "nuscenes" else None,
                            "center_dist_m": r.uniform(0, 1) if tp and protocol == "nuscenes" else None})
    for track_id in range(int(rng.integers(3, 7))):
        birth = int(rng.integers(0, N_FRAMES - 3))
        life = int(rng.integers(2, N_FRAMES - birth + 1))
        cls = str(rng.choice(["car", "pedestrian"]))
        for f in range(birth, birth + life):
            # a track may be relabelled late in its life: its class is the last one (the query's rule)
            label = "car" if f == birth + life - 1 and track_id == 0 else cls
            rows["tracks"].append({**base, "frame_idx": f, "timestamp_ns": _ts(f), "track_id": track_id,
                                   "class": label, "x_m": 5.0, "y_m": 0.0, "z_m": 0.0, "length_m": 4.0,
                                   "width_m": 2.0, "height_m": 1.5, "yaw_rad": 0.0, "vx_mps": 0.0, "vy_mps": 0.0,
                                   "age": f - birth + 3, "hits": 1})
    kinds = [("collision_vehicle", int(rng.integers(0, N_GT)), 0.6), ("collision_static", -1, 0.65),
             ("stop_sign", -1, 0.8), ("route_completed", -1, 1.0)]
    for kind, actor, penalty in kinds:
        if kind != "route_completed" and rng.random() < 0.25:
            continue
        frame = int(rng.integers(5, N_FRAMES)) if kind != "route_completed" else N_FRAMES - 1
        rows["events"].append({**base, "frame_idx": frame, "timestamp_ns": _ts(frame), "type": kind,
                               "actor_id": actor, "x_m": 0.0, "y_m": 0.0, "penalty": penalty, "description": kind})
    return rows


def _outcome(model: str, route: int, rep: int, eid: str | None, origin: str, source_id: str, at: datetime,
             ds: float, rc: float, collisions: int) -> dict:
    return {"episode_id": eid, "model": model, "route_id": ROUTES[route], "repetition": rep, "origin": origin,
            "source_id": source_id, "recorded_at": at, "status": "Completed" if rc == 100 else "Failed",
            "driving_score": ds, "route_completion": rc, "infraction_penalty": ds / rc,
            "collisions_vehicle": collisions, "collisions_pedestrian": 0, "collisions_static": 0,
            "collisions": collisions, "red_light": 0,
            "stop_sign": 0, "outside_route_lanes": 0, "route_deviation": 0, "blocked": 0, "timeout": 0,
            "route_length_m": 1000.0, "duration_s": 4.0}


def _arrow(table: str, rows: list[dict]) -> pa.Table:
    # The table's schema, not the first row's keys: a ground-truth row of matches has no score.
    return pa.Table.from_pylist(rows, schema=TABLES[table].schema)


def build(root: Path, seed: int = 13) -> Fixture:
    """Write the store under ``root``; returns it with the rows written."""
    rng = np.random.default_rng(seed)
    bev_rng = np.random.default_rng(seed + 1)
    per_model: dict[str, dict[str, list[dict]]] = {m: {} for m in MODELS}
    everything: dict[str, list[dict]] = {}
    t0 = datetime(2024, 5, 1, tzinfo=UTC)
    for k, (model, route, rep) in enumerate(EPISODES):
        eid = f"{model[0]}{route}{rep}" + "0" * 61
        rows = _episode(rng, model, route, rep, eid, bev_rng)
        rows["episodes"] = [{"episode_id": eid, "model": model, "route_id": ROUTES[route], "town": "Town05",
                             "repetition": rep, "hz": HZ, "detector": model.split("@")[0], "planner": "p",
                             "source": "test", "seed": k, "contract_version": 1, "status": "ok",
                             "truncated": False, "has_outcome": True, "n_frames": N_FRAMES,
                             "route_length_m": 1000.0, "route_vertices": 2, "lidar_frames": 0,
                             "source_path": f"/logs/{eid}.mcap", "file_size_bytes": 1,
                             "ingested_at": t0}]
        rc = float(rng.choice([100.0, 80.0, 55.0]))
        ds = rc * float(rng.uniform(0.4, 1.0))
        n_coll = sum(e["type"].startswith("collision") for e in rows["events"])
        rows["outcomes"] = [_outcome(model, route, rep, eid, "log", eid, t0, ds, rc, n_coll)]
        if (model, route, rep) == ("b@2", 1, 0):  # two leaderboard runs of this episode: the newer one counts
            rows["outcomes"] += [
                _outcome(model, route, rep, eid, "leaderboard", "f" * 64, t0 + timedelta(days=2), 12.5, 50.0, 3),
                _outcome(model, route, rep, eid, "leaderboard", "e" * 64, t0 + timedelta(days=1), 99.0, 100.0, 0)]
        rows["episode_metrics"] = [
            {"episode_id": eid, "model": model, "route_id": ROUTES[route], "metric": metric, "class": cls,
             "distance_bin": b, "value": float(rng.uniform()), "config_hash": "c"}
            for metric in ("NDS", "AP", "ID-NDS") for cls in ("all", "car", "pedestrian")
            for b in ("all", "0-20m", "20-40m")]
        for table, table_rows in rows.items():
            per_model[model].setdefault(table, []).extend(table_rows)
            everything.setdefault(table, []).extend(table_rows)
            write_table(root, table, _arrow(table, table_rows), name=eid if table != "outcomes" else
                        f"{eid}-outcomes", partition={"model": model})
    mm = []
    for model in MODELS:
        for metric in (*HEADLINE, "ADE", "FDE", "DS", "RC", "IS", "collisions"):
            outcome_like = metric in ("ADE", "FDE", "DS", "RC", "IS", "collisions")
            aggs = ("route_sum",) if metric == "collisions" else ("route_mean",) if outcome_like else (
                "route_mean", "pooled")
            classes = ("all",) if outcome_like else ("all", "car")
            bins = ("all",) if outcome_like else ("all", "0-20m")
            for agg in aggs:
                for cls in classes:
                    for b in bins:
                        mm.append({"model": model, "metric": metric, "class": cls, "distance_bin": b,
                                   "aggregation": agg, "value": float(rng.uniform(0, 2)), "n_routes": 3,
                                   "n_episodes": 4 if model == "a@1" else 3, "config_hash": "c"})
    write_table(root, "model_metrics", _arrow("model_metrics", mm), name="all")
    everything["model_metrics"] = mm
    return Fixture(root=root, tables={t: pl.from_arrow(_arrow(t, r)) for t, r in everything.items()})


@pytest.fixture(scope="session")
def named_store(tmp_path_factory: pytest.TempPathFactory) -> Fixture:
    """The store of this module, built once per session."""
    return build(tmp_path_factory.mktemp("named") / "store")
