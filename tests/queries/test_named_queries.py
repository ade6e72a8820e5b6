"""Every shipped named query against rows derived another way (polars over the rows the fixture wrote).

Each test runs a query through ``run_named`` (the sandbox path every caller takes) and compares the whole
result, column names and order included, with an expectation computed here from the fixture's rows. Most run
with parameters other than the defaults, so a parameter the SQL ignored would show.
"""

from __future__ import annotations

from typing import Any

import polars as pl
import pyarrow as pa
import pytest
from polars.testing import assert_frame_equal

from loopgap.queries import catalog, run_named
from loopgap.routes import route_order

COLLISION = pl.col("type").str.starts_with("collision")


def _same(result: pa.Table, expected: pl.DataFrame, order: list[str] | None = None) -> None:
    """The result holds exactly the expected rows and columns; with ``order``, also in the expected order."""
    got = pl.from_arrow(result)
    assert isinstance(got, pl.DataFrame)
    assert got.columns == expected.columns
    assert got.height == expected.height > 0
    if order is not None:
        got, expected = got.sort(order, nulls_last=True), expected.sort(order, nulls_last=True)
    assert_frame_equal(got, expected, check_dtypes=False, abs_tol=1e-9, rel_tol=1e-9)


def _outcome(fx: Any) -> pl.DataFrame:
    """One outcome per episode: a leaderboard record over the log's, then the newest, then the larger source id."""
    key = ["model", "route_id", "repetition"]
    return (fx.tables["outcomes"]
            .with_columns(lb=pl.col("origin") == "leaderboard")
            .sort([*key, "lb", "recorded_at", "source_id"], descending=[False, False, False, True, True, True])
            .group_by(key, maintain_order=True).first())


def test_every_query_has_a_test_here() -> None:
    tested = {name.removeprefix("test_") for name in globals() if name.startswith("test_")}
    assert set(catalog()) <= tested, f"named queries without a test: {sorted(set(catalog()) - tested)}"


def test_outcomes_per_model(named_store: Any) -> None:
    o = _outcome(named_store)
    per_route = o.group_by("model", "route_id").agg(
        pl.col("driving_score").mean().alias("ds"), pl.col("route_completion").mean().alias("rc"),
        pl.col("infraction_penalty").mean().alias("is_"), pl.col("collisions").sum(),
        (pl.col("route_length_m") * pl.col("route_completion") / 100).sum().alias("driven_m"),
        pl.len().alias("episodes"), (pl.col("origin") == "leaderboard").sum().alias("lb"))
    expected = per_route.group_by("model").agg(
        pl.col("episodes").sum(), pl.len().alias("routes"), pl.col("ds").mean().alias("DS"),
        pl.col("rc").mean().alias("RC"), pl.col("is_").mean().alias("IS"), pl.col("collisions").sum(),
        (pl.col("collisions").sum() / (pl.col("driven_m").sum() / 1000)).alias("collisions_per_km"),
        pl.col("lb").sum().alias("from_leaderboard")).sort("model")
    result = run_named(named_store.root, "outcomes_per_model")
    _same(result, expected)
    # One outcome per episode: b@2 route 1 has three (its log's, two leaderboard runs) and counts once, as
    # the newer leaderboard run (DS 12.5).
    rows = {r["model"]: r for r in result.to_pylist()}
    assert (rows["a@1"]["episodes"], rows["b@2"]["episodes"], rows["b@2"]["from_leaderboard"]) == (4, 3, 1)
    logs_b = named_store.tables["outcomes"].filter(pl.col("model") == "b@2", pl.col("origin") == "log",
                                                   pl.col("route_id") != "RouteScenario_10")  # conftest ROUTES[1]
    assert rows["b@2"]["DS"] == pytest.approx((logs_b["driving_score"].sum() + 12.5) / 3)
    only_b = run_named(named_store.root, "outcomes_per_model", {"model": "b@2"})
    _same(only_b, expected.filter(pl.col("model") == "b@2"))


HEADLINE_COLUMNS = ["AP", "AOS", "ID-AP", "nuScenes-AP", "NDS", "ID-NDS", "ATE", "ASE", "AOE", "AVE", "ADE", "FDE",
                    "DS", "RC", "IS", "collisions"]
FIXED = {"ADE", "FDE", "DS", "RC", "IS", "collisions"}


@pytest.mark.parametrize(("cls", "distance_bin", "aggregation"),
                         [("all", "all", "route_mean"), ("car", "0-20m", "pooled")])
def test_model_metrics_wide(named_store: Any, cls: str, distance_bin: str, aggregation: str) -> None:
    mm = named_store.tables["model_metrics"]
    rows = []
    for model in sorted(set(mm["model"])):
        row: dict[str, object] = {"model": model}
        for metric in HEADLINE_COLUMNS:
            c, b, aggs = ("all", "all", ("route_mean", "route_sum")) if metric in FIXED else (
                cls, distance_bin, (aggregation,))
            hit = mm.filter(pl.col("model") == model, pl.col("metric") == metric, pl.col("class") == c,
                            pl.col("distance_bin") == b, pl.col("aggregation").is_in(aggs))
            assert hit.height == 1
            row[metric] = hit["value"][0]
        row["n_routes"] = 3
        rows.append(row)
    params = {"class": cls, "distance_bin": distance_bin, "aggregation": aggregation}
    _same(run_named(named_store.root, "model_metrics_wide", params), pl.DataFrame(rows))


def test_worst_routes(named_store: Any) -> None:
    per_route = _outcome(named_store).group_by("model", "route_id").agg(
        pl.len().alias("repetitions"), pl.col("driving_score").mean().alias("DS"),
        pl.col("route_completion").mean().alias("RC"), pl.col("infraction_penalty").mean().alias("IS"),
        pl.col("collisions").sum(), pl.col("status").unique().sort().str.join("; "),
        pl.col("origin").unique().sort().str.join(", ").alias("source"))
    expected = (per_route.sort(["model", "DS", *route_order()])
                .with_columns(pl.int_range(1, pl.len() + 1).over("model").alias("rank"))
                .filter(pl.col("rank") <= 2)
                .select("model", "rank", "route_id", "repetitions", "DS", "RC", "IS", "collisions", "status",
                        "source"))
    assert expected.height == 4
    _same(run_named(named_store.root, "worst_routes", {"n": "2"}), expected)
    assert run_named(named_store.root, "worst_routes", {"n": 1, "model": "a@1"}).to_pylist() == \
        expected.filter(pl.col("model") == "a@1", pl.col("rank") == 1).to_dicts()


def test_metric_vs_ds(named_store: Any) -> None:
    t = named_store.tables
    em = t["episode_metrics"].filter(pl.col("metric") == "AP", pl.col("class") == "car",
                                     pl.col("distance_bin") == "0-20m")
    joined = (em.join(t["episodes"].select("episode_id", "repetition"), on="episode_id")
              .join(_outcome(named_store).select("model", "route_id", "repetition", "driving_score"),
                    on=["model", "route_id", "repetition"]))
    expected = joined.group_by("model", "route_id").agg(
        pl.len().alias("episodes"), pl.col("metric").first(), pl.col("value").mean(),
        pl.col("driving_score").mean().alias("DS")).sort(["model", *route_order()])
    params = {"metric": "AP", "class": "car", "distance_bin": "0-20m"}
    _same(run_named(named_store.root, "metric_vs_ds", params), expected)


@pytest.mark.parametrize("protocol", ["kitti", "kitti_bev", "nuscenes"])
def test_recall_by_distance(named_store: Any, protocol: str) -> None:
    gt = named_store.tables["matches"].filter(pl.col("side") == "ground_truth", pl.col("protocol") == protocol)
    assert not gt.is_empty()
    agg = [pl.len().alias("ground_truths"), pl.col("tp").sum().alias("found")]
    per_class = gt.group_by("model", "class", "distance_bin").agg(agg)
    pooled = gt.group_by("model", "distance_bin").agg(agg).with_columns(pl.lit("all").alias("class"))
    expected = (pl.concat([per_class, pooled.select(per_class.columns)])
                .with_columns((pl.col("found") / pl.col("ground_truths")).alias("recall")))
    result = run_named(named_store.root, "recall_by_distance", {"protocol": protocol})
    _same(result, expected, order=["model", "class", "distance_bin"])
    # Rows come class by class (the pooled 'all' last), bins from near to far with 'all' last.
    a = [(r["class"], r["distance_bin"]) for r in result.to_pylist() if r["model"] == "a@1"]
    assert a == [(c, b) for c in ("car", "pedestrian", "all") for b in ("0-20m", "20-40m", "all")]


def test_missed_before_collision(named_store: Any) -> None:
    t = named_store.tables
    collisions = t["events"].filter(COLLISION).select(
        "episode_id", "model", "route_id", pl.col("frame_idx").alias("collision_frame"),
        pl.col("type").alias("collision_type"), pl.col("actor_id").alias("collision_actor_id"),
        pl.col("timestamp_ns").alias("t_c"))
    near = (collisions.join(t["ground_truth"].select("episode_id", "frame_idx", "timestamp_ns", "id", "class",
                                                     "x_m", "y_m"), on="episode_id")
            .filter(pl.col("timestamp_ns").is_between(pl.col("t_c") - 1_000_000_000, pl.col("t_c")),
                    pl.col("x_m") ** 2 + pl.col("y_m") ** 2 <= 15.0**2))
    found = t["matches"].filter(pl.col("side") == "ground_truth", pl.col("distance_bin") == "all",
                                pl.col("protocol") == "nuscenes", pl.col("tp")).select(
        "episode_id", "frame_idx", pl.col("gt_id").alias("id"), pl.lit(True).alias("found"))
    expected = (near.join(found, on=["episode_id", "frame_idx", "id"], how="left")
                .group_by("model", "route_id", "episode_id", "collision_frame", "collision_type",
                          "collision_actor_id", pl.col("id").alias("gt_id"), "class")
                .agg(pl.len().alias("frames_within_radius"), pl.col("found").is_null().sum().alias("frames_missed"),
                     (pl.col("x_m") ** 2 + pl.col("y_m") ** 2).sqrt().min().alias("min_dist_m"))
                .filter(pl.col("frames_missed") > 0)
                .with_columns((pl.col("gt_id") == pl.col("collision_actor_id")).alias("is_collision_actor"))
                .select("model", "route_id", "episode_id", "collision_frame", "collision_type",
                        "collision_actor_id", "gt_id", "class", "is_collision_actor", "frames_within_radius",
                        "frames_missed", "min_dist_m"))
    result = run_named(named_store.root, "missed_before_collision", {"radius_m": "15", "window_s": 1.0})
    _same(result, expected, order=["episode_id", "collision_frame", "collision_type", "gt_id"])
    assert pl.from_arrow(result)["frames_within_radius"].max() <= 11  # 1 s at 10 Hz, both ends included


def test_corridor_false_positives(named_store: Any) -> None:
    t = named_store.tables
    # A detection's matches row names its row in the episode's detections (row_idx): the fixture wrote
    # them in order, so the row index is the position within the episode. The query has no row index and
    # finds the detection by frame, class and score instead; this is the independent route.
    dets = t["detections"].with_columns(pl.int_range(pl.len()).over("episode_id").alias("row_idx"))
    fp = t["matches"].filter(pl.col("side") == "detection", pl.col("distance_bin") == "all",
                             pl.col("protocol") == "kitti", ~pl.col("tp")).select("episode_id", "row_idx")
    hard = t["frames"].filter(pl.col("brake") >= 0.8, pl.col("speed_mps") >= 2.0).select(
        "model", "route_id", "episode_id", "frame_idx", "speed_mps", "brake")
    expected = (hard.join(dets.join(fp, on=["episode_id", "row_idx"]), on=["episode_id", "frame_idx"])
                .filter(pl.col("x_m") > 0, pl.col("x_m") <= 25.0, pl.col("y_m").abs() < 1.0)
                .select("model", "route_id", "episode_id", "frame_idx", "speed_mps", "brake", "class", "x_m", "y_m",
                        "score"))
    params = {"min_brake": "0.8", "min_speed_mps": "2", "half_width_m": "1.0", "ahead_m": "25",
              "protocol": "kitti"}
    _same(run_named(named_store.root, "corridor_false_positives", params),
          expected.sort(["model", *route_order(), "episode_id", "frame_idx", "x_m"]))


def test_track_age(named_store: Any) -> None:
    tracks = named_store.tables["tracks"].join(named_store.tables["episodes"].select("episode_id", "hz"),
                                               on="episode_id")
    per_track = tracks.sort("frame_idx").group_by("model", "episode_id", "track_id").agg(
        pl.col("class").last(), pl.len().alias("frames"), (pl.col("age").max() / pl.col("hz").first()).alias("age_s"))
    agg = [pl.len().alias("tracks"), pl.col("frames").mean().alias("mean_frames"),
           pl.col("age_s").mean().alias("mean_age_s"), pl.col("age_s").median().alias("median_age_s"),
           pl.col("age_s").quantile(0.9, interpolation="linear").alias("p90_age_s"),
           pl.col("age_s").max().alias("max_age_s"), (pl.col("age_s") < 1.5).mean().alias("short_share")]
    per_class = per_track.group_by("model", "class").agg(agg)
    pooled = per_track.group_by("model").agg(agg).with_columns(pl.lit("all").alias("class"))
    expected = pl.concat([per_class, pooled.select(per_class.columns)])
    result = run_named(named_store.root, "track_age", {"short_s": 1.5})
    _same(result, expected, order=["model", "class"])
    assert [r["class"] for r in result.to_pylist()][:3] == ["car", "pedestrian", "all"]


def test_infractions_by_type(named_store: Any) -> None:
    t = named_store.tables
    events = t["events"].filter(pl.col("type") != "route_completed")
    types = sorted({"collision_vehicle", "collision_pedestrian", "collision_static", "red_light", "stop_sign",
                    "outside_route_lanes", "route_deviation", "blocked", "timeout", *events["type"]})
    episodes = t["episodes"].group_by("model").agg(pl.len().alias("episodes"))
    km = (t["episodes"].join(_outcome(named_store), on=["model", "route_id", "repetition"])
          .group_by("model")
          .agg(((pl.col("route_length_m") * pl.col("route_completion") / 100).sum() / 1000).alias("km")))
    counts = events.group_by("model", "type").agg(
        pl.len().alias("n"), pl.col("episode_id").n_unique().alias("episodes_with"),
        pl.col("penalty").mean().alias("mean_penalty"))
    expected = (episodes.join(pl.DataFrame({"type": types}), how="cross")
                .join(counts, on=["model", "type"], how="left").join(km, on="model")
                .with_columns(pl.col("n").fill_null(0), pl.col("episodes_with").fill_null(0))
                .with_columns((pl.col("n") / pl.col("episodes")).alias("per_episode"),
                              (pl.col("n") / pl.col("km")).alias("per_km"))
                .select("model", "type", "n", "episodes_with", "episodes", "per_episode", "per_km", "mean_penalty")
                .sort("model", "type"))
    assert expected.filter(pl.col("n") == 0).height > 0  # the zero rows are part of what is checked
    _same(run_named(named_store.root, "infractions_by_type"), expected)


def test_collision_actor_detections(named_store: Any) -> None:
    t = named_store.tables
    window_ns = 1_500_000_000
    collisions = t["events"].filter(COLLISION).join(
        t["frames"].select("episode_id", pl.col("frame_idx").alias("f"), pl.col("timestamp_ns").alias("t_f")),
        on="episode_id").filter(pl.col("t_f").is_between(pl.col("timestamp_ns") - window_ns, pl.col("timestamp_ns"))
                                ).group_by("episode_id", "model", "route_id", "frame_idx", "type", "actor_id").agg(
        pl.col("f").min().alias("first_frame"))
    m = t["matches"].filter(pl.col("protocol") == "kitti", pl.col("distance_bin") == "all")
    rows = []
    for c in collisions.to_dicts():
        in_window = (pl.col("episode_id") == c["episode_id"]) & (pl.col("gt_id") == c["actor_id"]) & \
            pl.col("frame_idx").is_between(c["first_frame"], c["frame_idx"])
        gt = m.filter(in_window, pl.col("side") == "ground_truth")
        det = m.filter(in_window, pl.col("side") == "detection", pl.col("tp"))
        rows.append({"model": c["model"], "route_id": c["route_id"], "episode_id": c["episode_id"],
                     "collision_frame": c["frame_idx"], "collision_type": c["type"], "actor_id": c["actor_id"],
                     "frames_evaluated": gt.height, "frames_detected": int(gt["tp"].sum()),
                     "last_detected_frame": gt.filter(pl.col("tp"))["frame_idx"].max(),
                     "mean_score": det["score"].mean(), "mean_iou": det["iou"].mean(),
                     "mean_center_dist_m": det["center_dist_m"].mean()})
    expected = pl.DataFrame(rows, schema_overrides={"last_detected_frame": pl.Int64, "mean_score": pl.Float64,
                                                    "mean_iou": pl.Float64, "mean_center_dist_m": pl.Float64})
    assert expected.filter(pl.col("frames_detected") > 0).height > 0
    result = run_named(named_store.root, "collision_actor_detections", {"window_s": 1.5, "protocol": "kitti"})
    _same(result, expected.sort(["model", *route_order(), "episode_id", "collision_frame", "actor_id"]))
