"""The ``matches`` table: its rows are the kernel's evidence, they rebuild it exactly, and SQL can read them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.config import MetricsConfig
from loopgap.geometry import BEV_OF_BOX, bev_iou_pairs, iou3d_pairs
from loopgap.pipeline import plan, stages
from loopgap.pipeline.metrics import Matches, match_episode
from loopgap.pipeline.runner import RecomputeReport
from loopgap.store import open_store
from loopgap.store.layout import part_path
from loopgap.store.schemas import conform, spec

CFG = MetricsConfig()


def _part(root: Path, table: str, model: str, eid: str) -> pa.Table:
    return pq.read_table(part_path(root, table, eid, {"model": model}))


def _assert_same(a: Matches, b: Matches) -> None:
    assert a.slices == b.slices and a.classes == b.classes
    for side in ("det", "gt"):
        x, y = getattr(a, side), getattr(b, side)
        for f in dataclasses.fields(x):
            u, v = getattr(x, f.name), getattr(y, f.name)
            assert u.dtype == v.dtype, (side, f.name)
            assert u.tobytes() == v.tobytes(), (side, f.name)


def _one_episode(root: Path) -> tuple[str, str, str]:
    eps = open_store(root).table("episodes").sort("model", "route_id").collect()
    eid, model, route = eps.select("episode_id", "model", "route_id").row(eps.height - 1)
    return eid, model, route


def test_rows_agree_with_the_kernels_evidence(recomputed: tuple[Path, RecomputeReport]) -> None:
    root = recomputed[0]
    eid, model, _ = _one_episode(root)
    gt_t, det_t = _part(root, "ground_truth", model, eid), _part(root, "detections", model, eid)
    gt, det = stages.box_set(gt_t, CFG, scored=False), stages.box_set(det_t, CFG, scored=True)
    m = match_episode(gt, det, cfg=CFG)
    rows = pl.from_arrow(_part(root, "matches", model, eid))
    assert isinstance(rows, pl.DataFrame)
    assert rows.height == 3 * (len(m.det) + len(m.gt))
    gt_ids = gt_t.column("id").to_numpy()
    checked = 0
    for protocol, tp, partner, affinity, column in (
        ("kitti", m.det.kitti_tp, m.det.kitti_gt, m.det.kitti_iou, "iou"),
        ("kitti_bev", m.det.kitti_bev_tp, m.det.kitti_bev_gt, m.det.kitti_bev_iou, "iou"),
        ("nuscenes", m.det.nusc_tp, m.det.nusc_gt, m.det.trans_err_m, "center_dist_m"),
    ):
        d = rows.filter((pl.col("side") == "detection") & (pl.col("protocol") == protocol))
        g = rows.filter((pl.col("side") == "ground_truth") & (pl.col("protocol") == protocol))
        assert d["tp"].to_list() == tp.tolist()
        assert d["score"].to_numpy().tobytes() == m.det.score.tobytes()
        assert d["distance_bin"].to_list() == [m.slices[s] for s in m.det.slice_id]
        got = d[column].fill_null(np.nan).to_numpy()
        assert np.array_equal(got, affinity, equal_nan=True)
        # The partner named by row_idx is the kernel's partner, and it is the same actor in the same frame.
        g_rows, g_ids = g["row_idx"].to_numpy(), g["gt_id"].to_numpy()
        for i in np.flatnonzero(partner >= 0):
            assert d["partner_row_idx"][int(i)] == g_rows[partner[i]]
            assert d["gt_id"][int(i)] == g_ids[partner[i]] == gt_ids[g_rows[partner[i]]]
            assert d["frame_idx"][int(i)] == g["frame_idx"][int(partner[i])]
            checked += 1
        assert d.filter(~pl.col("tp"))["partner_row_idx"].null_count() == int((~tp).sum())
        # A ground truth is found exactly when some detection names it.
        assert g["tp"].sum() == int(tp.sum())
    assert checked > 50

    # KITTI: the IoU is the boxes' 3D IoU (kitti_bev: BEV IoU) and above the class's threshold; nuScenes: the
    # distance below 1 m.
    box_cols = ["x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad"]
    det_boxes = np.column_stack([det_t.column(c).to_numpy() for c in box_cols])
    gt_boxes = np.column_stack([gt_t.column(c).to_numpy() for c in box_cols])
    for protocol in ("kitti", "kitti_bev"):
        k = rows.filter((pl.col("side") == "detection") & (pl.col("protocol") == protocol) & pl.col("tp"))
        assert k.height > 0
        for r in k.head(20).iter_rows(named=True):
            a, b = gt_boxes[r["partner_row_idx"]][None], det_boxes[r["row_idx"]][None]
            want = iou3d_pairs(a, b)[0] if protocol == "kitti" else bev_iou_pairs(a[:, BEV_OF_BOX], b[:, BEV_OF_BOX])[0]
            assert r["iou"] == pytest.approx(want, abs=1e-9) and r["iou"] > r["iou_threshold"]
            assert r["iou_threshold"] == CFG.kitti_min_overlap[r["class"]]
    n = rows.filter((pl.col("protocol") == "nuscenes") & pl.col("tp"))
    assert (n["center_dist_m"] < n["center_dist_threshold_m"]).all()
    assert (n["center_dist_threshold_m"] == CFG.nusc_dist_th_m).all()


def test_table_rebuilds_the_kernels_matches_exactly(recomputed: tuple[Path, RecomputeReport]) -> None:
    root = recomputed[0]
    for eid, model, _ in open_store(root).table("episodes").select("episode_id", "model", "route_id").collect().rows():
        gt = stages.box_set(_part(root, "ground_truth", model, eid), CFG, scored=False)
        det = stages.box_set(_part(root, "detections", model, eid), CFG, scored=True)
        _assert_same(stages.stored_matches(_part(root, "matches", model, eid), CFG), match_episode(gt, det, cfg=CFG))


def _table(t: dict[str, object], name: str) -> pa.Table:
    s = spec(name).schema
    n = len(next(iter(t.values())))  # type: ignore[arg-type]
    return pa.table({f.name: pa.array(t[f.name], f.type) if f.name in t else pa.nulls(n, f.type) for f in s})


@pytest.mark.parametrize("case", ["empty", "no_detections", "no_ground_truth", "unevaluated", "unordered"])
def test_edge_cases_round_trip(case: str) -> None:
    rng = np.random.default_rng(3)
    n_gt, n_det = {"empty": (0, 0), "no_detections": (12, 0), "no_ground_truth": (0, 9)}.get(case, (30, 25))
    frames_gt, frames_det = rng.integers(0, 4, n_gt), rng.integers(0, 4, n_det)
    if case != "unordered":
        frames_gt, frames_det = np.sort(frames_gt), np.sort(frames_det)

    def boxes(n: int) -> dict[str, object]:
        xy = rng.uniform(-60, 60, (n, 2))
        return {"x_m": xy[:, 0], "y_m": xy[:, 1], "z_m": np.zeros(n), "length_m": np.full(n, 4.0),
                "width_m": np.full(n, 2.0), "height_m": np.full(n, 1.5), "yaw_rad": rng.uniform(-3, 3, n),
                "vx_mps": np.zeros(n), "vy_mps": np.zeros(n)}

    classes = ["car", "pedestrian", "bicycle" if case == "unevaluated" else "car"]
    gt_cls = [classes[i % 3] for i in range(n_gt)]
    gt = _table({"episode_id": ["e"] * n_gt, "model": ["m"] * n_gt, "route_id": ["r"] * n_gt, "frame_idx": frames_gt,
                 "timestamp_ns": frames_gt, "id": np.arange(n_gt) + 100, "class": gt_cls, **boxes(n_gt)},
                "ground_truth")
    det_b = boxes(n_det)
    if n_gt and n_det:  # some detections near ground truth, so that there are matches
        k = min(n_gt, n_det)
        det_b["x_m"][:k] = gt.column("x_m").to_numpy()[:k] + 0.1  # type: ignore[index]
        det_b["y_m"][:k] = gt.column("y_m").to_numpy()[:k]  # type: ignore[index]
        frames_det[:k] = frames_gt[:k]
    det = _table({"episode_id": ["e"] * n_det, "model": ["m"] * n_det, "route_id": ["r"] * n_det,
                  "frame_idx": frames_det, "timestamp_ns": frames_det, "class": [classes[i % 3] for i in range(n_det)],
                  "score": rng.uniform(0.1, 1.0, n_det), **det_b}, "detections")
    rows = stages.match_stage(episode_id="e", model="m", route_id="r", ground_truth=gt,
                              detections=det, cfg=CFG)
    assert rows.schema == spec("matches").schema
    want = match_episode(stages.box_set(gt, CFG, scored=False), stages.box_set(det, CFG, scored=True), cfg=CFG)
    _assert_same(stages.stored_matches(rows, CFG), want)
    if case not in ("empty", "no_ground_truth", "no_detections"):
        assert want.det.kitti_tp.any()


def test_rows_in_another_order_rebuild_the_same_matches(recomputed: tuple[Path, RecomputeReport]) -> None:
    """The rebuild slices each (side, protocol) run as the match stage writes them; rows in any other order
    (runs split and interleaved, each block's own order kept) take the filtering path and give the same."""
    from loopgap.pipeline.match_table import _blocks

    root = recomputed[0]
    eid, model, _ = _one_episode(root)
    rows = _part(root, "matches", model, eid)
    want = stages.stored_matches(rows, CFG)
    # The blocks dealt out like cards: the first row of every block, then every block's second row, ...; each
    # block keeps its own order, but no block is a run any more.
    block = np.array([f"{a}/{b}" for a, b in zip(rows.column("side").to_pylist(), rows.column("protocol").to_pylist(),
                                                  strict=True)])
    rank = np.zeros(len(block), dtype=np.int64)
    for name in np.unique(block):
        where = np.flatnonzero(block == name)
        rank[where] = np.arange(len(where))
    shuffled = rows.take(np.argsort(rank, kind="stable"))
    _assert_same(stages.stored_matches(shuffled, CFG), want)
    assert all(b.num_rows for b in _blocks(rows).values()), "the written order: one run per block, sliced"


def test_stored_matches_refuse_rows_of_another_configuration(recomputed: tuple[Path, RecomputeReport]) -> None:
    root = recomputed[0]
    eid, model, _ = _one_episode(root)
    rows = _part(root, "matches", model, eid)
    with pytest.raises(ValueError, match="distance_bin"):
        stages.stored_matches(rows, dataclasses.replace(CFG, distance_bins_m=(0.0, 25.0, 50.0)))
    with pytest.raises(ValueError, match="line up"):
        stages.stored_matches(rows.slice(1), CFG)


def test_pooled_metrics_from_the_table_equal_those_from_the_kernel(recomputed: tuple[Path, RecomputeReport]) -> None:
    """The aggregate stage reads the matches table; its model_metrics are those of the in-memory matches."""
    root = recomputed[0]
    store = open_store(root)
    episodes = store.table("episodes").collect()
    rows = store.table("episode_metrics").collect()
    outcomes = store.table("outcomes").collect()
    kernel = {}
    stored = {}
    for eid, model in episodes.select("episode_id", "model").iter_rows():
        gt = stages.box_set(_part(root, "ground_truth", model, eid), CFG, scored=False)
        det = stages.box_set(_part(root, "detections", model, eid), CFG, scored=True)
        kernel[eid] = match_episode(gt, det, cfg=CFG)
        stored[eid] = _part(root, "matches", model, eid)
    want = stages.aggregate(episodes=episodes, episode_rows=rows, outcomes=outcomes, matches=kernel, cfg=CFG)
    got = plan.stage("aggregate").fn(episodes=episodes, episode_metrics=rows, outcomes=outcomes, matches=stored,
                                     cfg=CFG)
    assert got.table.equals(want.model_metrics)
    on_disk = pq.read_table(root / "derived" / "model_metrics" / "model_metrics.parquet")
    assert on_disk.equals(conform(want.model_metrics, "model_metrics"))
    assert want.model_metrics.filter(pa.compute.equal(want.model_metrics.column("aggregation"), "pooled")).num_rows


def test_matches_is_queryable_with_loopgap_query(recomputed: tuple[Path, RecomputeReport]) -> None:
    root = recomputed[0]
    res = CliRunner().invoke(cli, ["query", "--store", str(root), "--format", "csv",
                                   "SELECT protocol, count(*) AS n, sum(tp::int) AS tp FROM matches "
                                   "WHERE side = 'detection' AND distance_bin = 'all' GROUP BY protocol "
                                   "ORDER BY protocol"])
    assert res.exit_code == 0, res.output
    lines = [ln.replace('"', "") for ln in res.output.strip().splitlines()]
    assert lines[0] == "protocol,n,tp" and [ln.split(",")[0] for ln in lines[1:]] == ["kitti", "kitti_bev", "nuscenes"]
    # "Which detections matched which ground truth": every matched detection finds its partner by key.
    store = open_store(root)
    n_tp = store.sql("SELECT count(*) FROM matches WHERE side = 'detection' AND tp").column(0)[0].as_py()
    joined = store.sql(
        "SELECT count(*) FROM matches m JOIN ground_truth g ON g.episode_id = m.episode_id "
        "AND g.frame_idx = m.frame_idx AND g.id = m.gt_id AND g.class = m.class "
        "WHERE m.side = 'detection' AND m.tp").column(0)[0].as_py()
    assert n_tp > 0 and joined == n_tp


def test_the_aggregate_reads_only_matches_of_the_current_configuration(recomputed: tuple[Path, RecomputeReport],
                                                                       tmp_path: Path) -> None:
    """A part written under another metric configuration (a run killed after its matches, before its
    metrics) is not pooled: the footer's statistics say which configuration it holds."""
    from loopgap.pipeline.runner import _written_with
    from loopgap.store.packs import Location

    root = recomputed[0]
    eid, model, _ = _one_episode(root)
    path = part_path(root, "matches", eid, {"model": model})
    chash = stages.config_hash(CFG)
    assert _written_with(Location(path), chash) and not _written_with(Location(path), "0" * 16)
    rows = pq.read_table(path)
    other = rows.set_column(rows.schema.get_field_index("config_hash"), "config_hash",
                            pa.array(["0" * 16] * rows.num_rows))
    pq.write_table(other, tmp_path / "other.parquet")
    assert not _written_with(Location(tmp_path / "other.parquet"), chash)
    pq.write_table(rows.slice(0, 0), tmp_path / "empty.parquet")
    assert _written_with(Location(tmp_path / "empty.parquet"), chash)
    # In a pack, one row group can hold two episodes of different configurations: the statistics of that
    # group say "mixed", and each episode's own rows decide.
    n = rows.num_rows
    pq.write_table(pa.concat_tables([rows, other.cast(rows.schema)]), tmp_path / "pack.parquet", row_group_size=2 * n)
    assert _written_with(Location(tmp_path / "pack.parquet", ((0, n),)), chash)
    assert not _written_with(Location(tmp_path / "pack.parquet", ((n, 2 * n),)), chash)
    assert _written_with(Location(tmp_path / "pack.parquet", ((n, 2 * n),)), "0" * 16)
    assert _written_with(Location(tmp_path / "pack.parquet", ((n, n),)), "1" * 16)
