"""The one source of truth for every table of the store.

Each table is one Arrow schema. Every field carries its ``unit``, ``frame`` (``ego``, ``world`` or empty) and a
one-line ``doc`` in its field metadata, and whether it is ``categorical`` (few distinct values: Parquet keeps a
dictionary for it). The schema metadata carries ``schema_version`` and the table's description. Everything else
is derived from :data:`TABLES`: the polars dtypes (:func:`polars_schema`), the DuckDB views
(:mod:`loopgap.store.catalog`), the ``loopgap schema`` output and ``docs/tables.md`` (:func:`tables_markdown`).
Data is checked against it once, when it is written (:func:`conform`).

Conventions (ARCHITECTURE.md): units are suffixes of the column names (``_m``, ``_rad``, ``_mps``, ``_ns``,
``_s``); boxes and velocities are in the ego frame of their frame, poses in the world frame; ``episode_id`` is
the SHA-256 of the MCAP file's bytes; ``timestamp_ns`` is the MCAP log time. Every base table carries
``episode_id``, ``model`` and ``route_id`` so that any table can be grouped without a join.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Final, Literal

import pyarrow as pa

from loopgap.errors import SchemaMismatchError, UnknownTableError

if TYPE_CHECKING:
    import polars as pl

#: Version of the store's table layout. Bump it when a column changes meaning or type. 2: outcomes.recorded_at
#: (a store of version 1 is upgraded in place by ingest and recompute, :mod:`loopgap.ingest.upgrade`).
SCHEMA_VERSION: Final = 3

Kind = Literal["base", "derived"]


def _f(name: str, dtype: pa.DataType, unit: str, doc: str, *, frame: str = "", categorical: bool = False,
       nullable: bool = False) -> pa.Field:
    meta = {"unit": unit, "frame": frame, "doc": doc, "categorical": "1" if categorical else "0"}
    return pa.field(name, dtype, nullable=nullable, metadata=meta)


_STR = pa.string()
_ROUTE_DOC = ("Route id: the leaderboard's RouteScenario_<id>, an eval set's route_000, any name; listed in natural "
              "order, ORDER BY route_key(route_id) (docs/log-format.md, Route ids).")
_F64 = pa.float64()
_I64 = pa.int64()
_I32 = pa.int32()


def _keys() -> list[pa.Field]:
    return [
        _f("episode_id", _STR, "", "SHA-256 (hex) of the MCAP file's bytes.", categorical=True),
        _f("model", _STR, "", "Detector profile, '<architecture>@<checkpoint>'.", categorical=True),
        _f("route_id", _STR, "", _ROUTE_DOC, categorical=True),
    ]


def _frame_keys() -> list[pa.Field]:
    return [*_keys(),
            _f("frame_idx", _I64, "1", "Frame index, from 0."),
            _f("timestamp_ns", _I64, "ns", "Simulation time of the frame (MCAP log time).")]


def _box(nullable_velocity: bool) -> list[pa.Field]:
    return [
        _f("class", _STR, "", "Object class: car or pedestrian.", categorical=True),
        _f("x_m", _F64, "m", "Box centre, forward.", frame="ego"),
        _f("y_m", _F64, "m", "Box centre, left.", frame="ego"),
        _f("z_m", _F64, "m", "Box centre, up.", frame="ego"),
        _f("length_m", _F64, "m", "Extent along the heading.", frame="ego"),
        _f("width_m", _F64, "m", "Extent across the heading.", frame="ego"),
        _f("height_m", _F64, "m", "Vertical extent.", frame="ego"),
        _f("yaw_rad", _F64, "rad", "Heading, counter-clockwise from +x, in (-pi, pi].", frame="ego"),
        _f("vx_mps", _F64, "m/s", "Velocity over ground, forward component" +
           ("; null when the detector gives none." if nullable_velocity else "."), frame="ego",
           nullable=nullable_velocity),
        _f("vy_mps", _F64, "m/s", "Velocity over ground, left component" +
           ("; null when the detector gives none." if nullable_velocity else "."), frame="ego",
           nullable=nullable_velocity),
    ]


def _schema(doc: str, fields: list[pa.Field]) -> pa.Schema:
    return pa.schema(fields, metadata={"schema_version": str(SCHEMA_VERSION), "doc": doc})


_COUNTS = [
    ("collisions_vehicle", "Collisions with vehicles."),
    ("collisions_pedestrian", "Collisions with pedestrians."),
    ("collisions_static", "Collisions with static objects (leaderboard: collisions_layout)."),
    ("collisions", "collisions_vehicle + collisions_pedestrian + collisions_static (the study's #collisions)."),
    ("red_light", "Red-light infractions."),
    ("stop_sign", "Stop-sign infractions."),
    ("outside_route_lanes", "Outside-route-lanes infractions (0 or 1 per route; its share of the route is in the "
                            "infraction penalty as 1 - pct/100)."),
    ("route_deviation", "Route deviations (terminating)."),
    ("blocked", "Agent blocked (terminating)."),
    ("timeout", "Route timeout (terminating)."),
]

EPISODES = _schema("One row per ingested episode log: its identity, provenance and completeness.", [
    *_keys(),
    _f("town", _STR, "", "Town (map) name.", categorical=True),
    _f("repetition", _I32, "1", "Repetition index of this (model, route)."),
    _f("hz", _F64, "Hz", "Frame rate."),
    _f("detector", _STR, "", "Detector architecture name.", categorical=True),
    _f("planner", _STR, "", "Planner name.", categorical=True),
    _f("source", _STR, "", "Who wrote the log (loopgap-sim, carla, foreign).", categorical=True),
    _f("seed", _I64, "1", "Scenario seed (-1 if not applicable)."),
    _f("contract_version", _I32, "1", "Episode-log contract version of the file (0 for foreign logs)."),
    _f("status", _STR, "", "ok, or incomplete (truncated file or no outcome).", categorical=True),
    _f("truncated", pa.bool_(), "", "The file had no summary and was salvaged chunk by chunk."),
    _f("has_outcome", pa.bool_(), "", "An /episode/outcome message was read."),
    _f("n_frames", _I64, "1", "Rows in frames."),
    _f("start_ns", _I64, "ns", "First message log time.", nullable=True),
    _f("end_ns", _I64, "ns", "Last message log time.", nullable=True),
    _f("route_length_m", _F64, "m", "Route length from /route.", nullable=True),
    _f("route_vertices", _I64, "1", "Vertices of the route polyline."),
    _f("lidar_frames", _I64, "1", "Frames with a point cloud (never decoded by ingest)."),
    _f("source_path", _STR, "", "Path of the log when it was ingested."),
    _f("file_size_bytes", _I64, "B", "Size of the log file."),
    _f("ingested_at", pa.timestamp("us", tz="UTC"), "", "When it was ingested."),
])

FRAMES = _schema("One row per ego frame (/ego/state), with per-frame object counts and LiDAR size.", [
    *_frame_keys(),
    _f("ego_x_m", _F64, "m", "Ego position (rear-axle centre), world x.", frame="world", nullable=True),
    _f("ego_y_m", _F64, "m", "Ego position, world y.", frame="world", nullable=True),
    _f("ego_yaw_rad", _F64, "rad", "Ego heading, counter-clockwise from world +x.", frame="world", nullable=True),
    _f("speed_mps", _F64, "m/s", "Ego speed over ground.", nullable=True),
    _f("steer", _F64, "1", "Steering command in [-1, 1], positive to the left.", nullable=True),
    _f("throttle", _F64, "1", "Throttle command in [0, 1].", nullable=True),
    _f("brake", _F64, "1", "Brake command in [0, 1].", nullable=True),
    _f("n_ground_truth", _I32, "1", "Ground-truth objects in the frame."),
    _f("n_detections", _I32, "1", "Detections in the frame."),
    _f("n_tracks", _I32, "1", "Tracks in the frame."),
    _f("lidar_points", _I64, "1", "Points of the frame's cloud; null without one.", nullable=True),
    _f("lidar_bytes", _I64, "B", "Size of the frame's cloud message; null without one.", nullable=True),
])

GROUND_TRUTH = _schema("One row per ground-truth object per frame (/ground_truth/objects).", [
    *_frame_keys(),
    _f("id", _I64, "1", "Actor id, stable over the episode."),
    *_box(nullable_velocity=False),
])

DETECTIONS = _schema("One row per detection per frame (/perception/detections), after score threshold and NMS.", [
    *_frame_keys(),
    *_box(nullable_velocity=True),
    _f("score", _F64, "1", "Confidence in [0, 1]."),
])

TRACKS = _schema("One row per track per frame (/perception/tracks): what the planner saw.", [
    *_frame_keys(),
    _f("track_id", _I64, "1", "Track id, stable while the track lives."),
    *_box(nullable_velocity=False),
    _f("age", _I64, "1", "Frames since the track was born."),
    _f("hits", _I64, "1", "Consecutive frames with a matched detection."),
])

WAYPOINTS = _schema("One row per planned waypoint per frame, given perception and given ground truth.", [
    *_frame_keys(),
    _f("given", _STR, "", "perception (/planner/waypoints) or ground_truth (/planner/waypoints_gt).",
       categorical=True),
    _f("waypoint_idx", _I32, "1", "Index of the waypoint in the plan, from 0."),
    _f("dt_s", _F64, "s", "Time between waypoints."),
    _f("x_m", _F64, "m", "Waypoint, forward.", frame="ego"),
    _f("y_m", _F64, "m", "Waypoint, left.", frame="ego"),
])

EVENTS = _schema("One row per infraction or termination event (/events).", [
    *_frame_keys(),
    _f("type", _STR, "", "Event type (collision_vehicle, red_light, ...).", categorical=True),
    _f("actor_id", _I64, "1", "Other actor's id for collisions, -1 otherwise."),
    _f("x_m", _F64, "m", "Where it happened, world x.", frame="world"),
    _f("y_m", _F64, "m", "Where it happened, world y.", frame="world"),
    _f("penalty", _F64, "1", "Multiplier applied to the infraction penalty (1 = none)."),
    _f("description", _STR, "", "Human-readable message."),
])

OUTCOMES = _schema(
    "One row per driving outcome: from a log's /episode/outcome or a CARLA leaderboard record, so an episode "
    "can have several (its log's and one per imported leaderboard run). The view `outcome` keeps the one that "
    "counts per (model, route_id, repetition): a leaderboard record over the log's, then the newest "
    "recorded_at, then the larger source_id; join on that view, not on this table. episode_id is null for a "
    "leaderboard record that matched no ingested episode when it was imported.", [
        _f("episode_id", _STR, "", "The episode's id; null for an unmatched leaderboard record.", categorical=True,
           nullable=True),
        _f("model", _STR, "", "Detector profile, '<architecture>@<checkpoint>'.", categorical=True),
        _f("route_id", _STR, "", _ROUTE_DOC, categorical=True),
        _f("repetition", _I32, "1", "Repetition index of this (model, route)."),
        _f("origin", _STR, "", "log (/episode/outcome) or leaderboard (results JSON).", categorical=True),
        _f("source_id", _STR, "", "SHA-256 of the file the row came from.", categorical=True),
        _f("recorded_at", pa.timestamp("us", tz="UTC"), "", "Modification time (UTC) of the file the row came "
           "from, when it was ingested; neither a log's outcome nor a leaderboard checkpoint has a time of its "
           "own. Of several runs of one episode the newest counts (the outcome view)."),
        _f("status", _STR, "", "Leaderboard status string.", categorical=True),
        _f("driving_score", _F64, "1", "Driving score DS = RC x IS, in [0, 100]."),
        _f("route_completion", _F64, "1", "Route completion RC, percent in [0, 100]."),
        _f("infraction_penalty", _F64, "1", "Infraction score IS, product of the penalty multipliers, [0, 1]."),
        *[_f(name, _I64, "1", doc) for name, doc in _COUNTS],
        _f("route_length_m", _F64, "m", "Route length."),
        _f("duration_s", _F64, "s", "Simulated (game) time of the episode."),
    ])

EPISODE_METRICS = _schema("Offline metrics per episode, long format (written by the pipeline).", [
    _f("episode_id", _STR, "", "SHA-256 (hex) of the MCAP file's bytes.", categorical=True),
    _f("model", _STR, "", "Detector profile.", categorical=True),
    _f("route_id", _STR, "", _ROUTE_DOC, categorical=True),
    _f("metric", _STR, "", "Metric name (AP, AOS, NDS, ID-AP, ATE, ADE, ...).", categorical=True),
    _f("class", _STR, "", "Object class, or 'all' for the class mean.", categorical=True),
    _f("distance_bin", _STR, "", "Range bin such as '0-20m', or 'all'.", categorical=True),
    _f("value", _F64, "", "Metric value (unit per metric; see docs/metrics.md).", nullable=True),
    _f("config_hash", _STR, "", "Hash of the metric configuration that produced the value.", categorical=True),
])

MATCHES = _schema(
    "Which detection matched which ground truth: one row per detection and per ground truth of an episode, per "
    "protocol (kitti: 3D IoU, kitti_bev: BEV IoU, nuscenes: BEV centre distance) and distance bin, as the metric "
    "kernels matched them (written by the pipeline; model_metrics' pooled rows are summarised from it). A box "
    "appears in the 'all' bin and in the bin of its distance, if it is evaluated (known class, within range).", [
        _f("episode_id", _STR, "", "SHA-256 (hex) of the MCAP file's bytes.", categorical=True),
        _f("model", _STR, "", "Detector profile.", categorical=True),
        _f("route_id", _STR, "", _ROUTE_DOC, categorical=True),
        _f("protocol", _STR, "", "kitti (ground truth takes the free detection of largest 3D IoU, in array "
           "order, every detection admitted), kitti_bev (the same with the rotated BEV IoU of the footprints: "
           "KITTI's BEV metric; its rows have the kitti columns) or nuscenes (detections by descending score "
           "take the nearest free ground truth); see docs/metrics.md.", categorical=True),
        _f("distance_bin", _STR, "", "Range bin the boxes were matched in, such as '0-20m', or 'all' (whole "
           "range); boxes are filtered by bin before matching.", categorical=True),
        _f("side", _STR, "", "detection or ground_truth: which table the row's box comes from.",
           categorical=True),
        _f("frame_idx", _I64, "1", "Frame of the box (both partners of a match share it)."),
        _f("row_idx", _I64, "1", "Row of the box in the episode's detections or ground_truth part, from 0 "
           "(the order ingest wrote them, which is the log's order)."),
        _f("class", _STR, "", "Object class of the box (partners share it).", categorical=True),
        _f("gt_id", _I64, "1", "Actor id of the ground truth: the row's own (side ground_truth) or its "
           "partner's (side detection); null for an unmatched detection.", nullable=True),
        _f("partner_row_idx", _I64, "1", "row_idx of the matched partner on the other side; null: unmatched.",
           nullable=True),
        _f("tp", pa.bool_(), "", "Matched: a true positive detection, or a ground truth found."),
        _f("score", _F64, "1", "Detection confidence; null on ground-truth rows.", nullable=True),
        _f("dist_m", _F64, "m", "BEV distance of the box to the ego.", frame="ego"),
        _f("weight", _F64, "1", "Inverse-distance weight 1 / max(dist_m, id_min_distance_m) ** id_power."),
        _f("iou", _F64, "1", "kitti: 3D IoU of the match, kitti_bev: its BEV IoU; null when unmatched or "
           "on nuscenes rows.",
           nullable=True),
        _f("iou_threshold", _F64, "1", "kitti: the class's minimum overlap (a match needs iou > it); null on "
           "nuscenes rows.", nullable=True),
        _f("center_dist_m", _F64, "m", "nuscenes: BEV centre distance of the match (the ATE term); null when "
           "unmatched or on kitti rows.", nullable=True),
        _f("center_dist_threshold_m", _F64, "m", "nuscenes: a match needs center_dist_m < it; null on kitti "
           "rows.", nullable=True),
        _f("gt_weight", _F64, "1", "nuscenes detection rows: weight of the matched ground truth; null "
           "otherwise.", nullable=True),
        _f("scale_err", _F64, "1", "nuscenes detection rows: ASE term, 1 - IoU of the sizes aligned; null "
           "otherwise.", nullable=True),
        _f("orient_err_rad", _F64, "rad", "nuscenes detection rows: AOE term, smallest yaw difference; null "
           "otherwise.", nullable=True),
        _f("vel_err_mps", _F64, "m/s", "nuscenes detection rows: AVE term, L2 velocity difference; null when "
           "unmatched, a velocity is unknown, or otherwise.", nullable=True),
        _f("pass1_tp", pa.bool_(), "", "kitti detection rows: true positive of KITTI's first pass (threshold "
           "discovery); null otherwise.", nullable=True),
        _f("pass1_gt_weight", _F64, "1", "kitti detection rows: weight of the first-pass ground truth; null "
           "otherwise.", nullable=True),
        _f("d_tp", _F64, "1", "kitti detection rows: change of the true-positive count when the score "
           "threshold reaches this detection's score (sum over score >= t = KITTI's count at t).",
           nullable=True),
        _f("d_fp", _F64, "1", "kitti detection rows: same for false positives.", nullable=True),
        _f("d_sim", _F64, "1", "kitti detection rows: same for the summed orientation similarity "
           "(1 + cos dyaw) / 2.", nullable=True),
        _f("d_tp_w", _F64, "1", "kitti detection rows: same for the summed weight of matched ground truths.",
           nullable=True),
        _f("d_fp_w", _F64, "1", "kitti detection rows: same for the summed weight of false positives.",
           nullable=True),
        _f("config_hash", _STR, "", "Hash of the metric configuration the matching ran with.", categorical=True),
    ])

MODEL_METRICS = _schema("Per-model aggregates: a metric or outcome averaged over the model's routes.", [
    _f("model", _STR, "", "Detector profile.", categorical=True),
    _f("metric", _STR, "", "Metric or outcome name.", categorical=True),
    _f("class", _STR, "", "Object class, or 'all'.", categorical=True),
    _f("distance_bin", _STR, "", "Range bin such as '0-20m', or 'all'.", categorical=True),
    _f("aggregation", _STR, "", "route_mean (mean over routes of the per-route mean; the study's protocol), "
       "route_sum (#collisions: total over routes) or pooled (summarised over all the model's matches).",
       categorical=True),
    _f("value", _F64, "", "The aggregated value.", nullable=True),
    _f("n_routes", _I64, "1", "Routes averaged over."),
    _f("n_episodes", _I64, "1", "Episodes behind those routes."),
    _f("config_hash", _STR, "", "Hash of the configuration that produced the value.", categorical=True),
])

CORRELATIONS = _schema("Correlation of each offline metric with each online outcome over models.", [
    _f("metric", _STR, "", "Offline metric name.", categorical=True),
    _f("outcome", _STR, "", "Online outcome name (DS, collisions, RC, IS).", categorical=True),
    _f("method", _STR, "", "pearson, spearman or kendall.", categorical=True),
    _f("level", _STR, "", "model (one point per model) or route (one per model and route).", categorical=True),
    _f("r", _F64, "1", "Signed coefficient; null when undefined.", nullable=True),
    _f("abs_r", _F64, "1", "|r|, as the paper reports it.", nullable=True),
    _f("pvalue", _F64, "1", "Two-sided p-value.", nullable=True),
    _f("ci_low", _F64, "1", "Lower bound of the bootstrap CI of r.", nullable=True),
    _f("ci_high", _F64, "1", "Upper bound of the bootstrap CI of r.", nullable=True),
    _f("n", _I64, "1", "Points (models or model-route pairs) used."),
    _f("n_boot", _I64, "1", "Valid bootstrap resamples behind the CI."),
    _f("config_hash", _STR, "", "Hash of the configuration that produced the value.", categorical=True),
])


@dataclass(frozen=True)
class TableSpec:
    """One table of the store.

    Attributes:
        name: Table name (directory name and DuckDB view name).
        schema: The Arrow schema (with field and schema metadata).
        kind: ``base`` (under ``tables/``, one file per episode) or ``derived`` (under ``derived/``).
        partition_by: Hive partition columns of the directory layout.
        primary_key: Columns that identify a row.
        cluster_by: Columns a pack groups its rows by, every row group holding one value of them, so that a
            query filtering on them skips the other values' row groups (:mod:`loopgap.store.packs`).
    """

    name: str
    schema: pa.Schema
    kind: Kind
    partition_by: tuple[str, ...]
    primary_key: tuple[str, ...]
    cluster_by: tuple[str, ...] = ()

    @property
    def doc(self) -> str:
        """The table's one-line description."""
        return (self.schema.metadata or {}).get(b"doc", b"").decode()

    @property
    def columns(self) -> tuple[str, ...]:
        """Column names in order."""
        return tuple(self.schema.names)

    @property
    def categorical(self) -> tuple[str, ...]:
        """Columns Parquet keeps a dictionary for."""
        return tuple(f.name for f in self.schema if _meta(f, "categorical") == "1")


def _meta(f: pa.Field, key: str) -> str:
    return (f.metadata or {}).get(key.encode(), b"").decode()


_FK = ("episode_id", "frame_idx")
#: Every table, base tables first, in the order the docs list them.
TABLES: Final[dict[str, TableSpec]] = {s.name: s for s in (
    TableSpec("episodes", EPISODES, "base", ("model",), ("episode_id",)),
    TableSpec("frames", FRAMES, "base", ("model",), _FK),
    TableSpec("ground_truth", GROUND_TRUTH, "base", ("model",), (*_FK, "id")),
    TableSpec("detections", DETECTIONS, "base", ("model",), _FK),
    TableSpec("tracks", TRACKS, "base", ("model",), (*_FK, "track_id")),
    TableSpec("waypoints", WAYPOINTS, "base", ("model",), (*_FK, "given", "waypoint_idx")),
    TableSpec("events", EVENTS, "base", ("model",), (*_FK, "type")),
    TableSpec("outcomes", OUTCOMES, "base", ("model",), ("source_id", "model", "route_id", "repetition")),
    # Every query of matches names one protocol and one distance bin, and each is a sixth of the rows or less:
    # clustered by them, the collision queries on a Longest6-scale store took 0.34-0.40 s, not 0.57-0.71 s.
    TableSpec("matches", MATCHES, "derived", ("model",),
              ("episode_id", "protocol", "distance_bin", "side", "row_idx", "config_hash"),
              cluster_by=("protocol", "distance_bin")),
    TableSpec("episode_metrics", EPISODE_METRICS, "derived", ("model",),
              ("episode_id", "metric", "class", "distance_bin", "config_hash")),
    TableSpec("model_metrics", MODEL_METRICS, "derived", (),
              ("model", "metric", "class", "distance_bin", "aggregation", "config_hash")),
    TableSpec("correlations", CORRELATIONS, "derived", (), ("metric", "outcome", "method", "level", "config_hash")),
)}
#: Tables filled by ``loopgap ingest``.
BASE_TABLES: Final = tuple(n for n, s in TABLES.items() if s.kind == "base")
#: Tables filled by later pipeline stages.
DERIVED_TABLES: Final = tuple(n for n, s in TABLES.items() if s.kind == "derived")


def spec(name: str) -> TableSpec:
    """The spec of a table.

    Raises:
        UnknownTableError: No such table (a ``KeyError`` that lists the known ones).
    """
    try:
        return TABLES[name]
    except KeyError:
        raise UnknownTableError(name, tuple(TABLES)) from None


def polars_schema(name: str) -> pl.Schema:
    """The polars dtypes of a table, derived from its Arrow schema."""
    import polars as pl

    return pl.DataFrame(spec(name).schema.empty_table()).schema


def conform(data: pa.Table, name: str) -> pa.Table:
    """Check a table against its schema and return it in the schema's column order, types and metadata.

    Safe casts (int32 -> int64, null-typed columns, float literals that are integers) are applied; anything
    else is an error. Missing columns that are nullable are filled with nulls.

    Args:
        data: The rows to write.
        name: The table name.

    Returns:
        The same rows with exactly the table's schema.

    Raises:
        SchemaMismatchError: A column is missing, extra, of an incompatible type, or null where it may not be.
    """
    target = spec(name).schema
    if data.schema.names == target.names and data.schema.types == target.types:
        # The common case (ingest builds its tables to the schema): only the null check is left. A quarter
        # of the general path's cost, which is paid eight times per ingested episode.
        for f, col in zip(target, data.columns, strict=True):
            if not f.nullable and col.null_count:
                raise SchemaMismatchError(name, f"column {f.name}: {col.null_count} nulls in a non-nullable column")
        return pa.Table.from_arrays(data.columns, schema=target)
    have = set(data.schema.names)
    missing = [f.name for f in target if f.name not in have and not f.nullable]
    extra = [n for n in data.schema.names if n not in target.names]
    if missing or extra:
        parts = ([f"missing columns {', '.join(missing)}"] if missing else []) + (
            [f"unexpected columns {', '.join(extra)}"] if extra else [])
        raise SchemaMismatchError(name, "; ".join(parts))
    arrays = []
    for f in target:
        if f.name not in have:
            arrays.append(pa.nulls(data.num_rows, f.type))
            continue
        col = data.column(f.name)
        if col.type != f.type:
            # Numbers would cast to text without a word: a route index 7 would become the id "7", not the
            # RouteScenario_7 it reads as (loopgap.routes), and a number in a label column is a mistake.
            if pa.types.is_string(f.type) and not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)
                                                   or pa.types.is_dictionary(col.type) or pa.types.is_null(col.type)):
                raise SchemaMismatchError(name, f"column {f.name}: cannot cast {col.type} to {f.type} (a string "
                                          "column takes strings)")
            try:
                col = col.cast(f.type, safe=True)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                raise SchemaMismatchError(name, f"column {f.name}: cannot cast {col.type} to {f.type} ({exc})") \
                    from None
        if not f.nullable and col.null_count:
            raise SchemaMismatchError(name, f"column {f.name}: {col.null_count} nulls in a non-nullable column")
        arrays.append(col)
    return pa.Table.from_arrays(arrays, schema=target)


_TYPE_NAMES = {pa.string(): "string", pa.float64(): "float64", pa.int64(): "int64", pa.int32(): "int32",
               pa.bool_(): "bool", pa.timestamp("us", tz="UTC"): "timestamp[us, UTC]"}


def type_name(t: pa.DataType) -> str:
    """Short name of an Arrow type for docs."""
    return _TYPE_NAMES.get(t, str(t))


def describe(name: str) -> list[dict[str, str]]:
    """One dict per column: name, type, unit, frame, nullable, doc (what ``loopgap schema`` prints)."""
    s = spec(name)
    return [{"column": f.name, "type": type_name(f.type), "unit": _meta(f, "unit"), "frame": _meta(f, "frame"),
             "nullable": "yes" if f.nullable else "", "doc": _meta(f, "doc")} for f in s.schema]


def tables_markdown() -> str:
    """``docs/tables.md``: every table with its columns, generated from :data:`TABLES`."""
    lines = [
        "# Store tables",
        "",
        "Generated from `src/loopgap/store/schemas.py` by `loopgap schema --markdown`; do not edit by hand "
        "(a test regenerates it and compares).",
        "",
        f"Schema version: {SCHEMA_VERSION}. Base tables live under `<root>/tables/<table>/model=<m>/"
        "<episode_id>.parquet`, derived tables under `<root>/derived/<table>/`; `loopgap recompute` merges a "
        "partition's parts into `pack-<digest>.parquet` files (docs/ingest.md, Packs). Every table is a view of "
        "the same name in `<root>/catalog.duckdb`.",
        "",
    ]
    for name, s in TABLES.items():
        layout = "tables" if s.kind == "base" else "derived"
        part = "/".join(f"{p}=<{p}>" for p in s.partition_by)
        lines += [f"## `{name}` ({s.kind})", "", s.doc, "",
                  f"Path: `<root>/{layout}/{name}/{part + '/' if part else ''}<part>.parquet`. "
                  f"Key: {', '.join(f'`{k}`' for k in s.primary_key)}."
                  + (f" Packs are clustered by {', '.join(f'`{k}`' for k in s.cluster_by)}: each row group holds "
                     "one value of them, so a filter on them skips the others' row groups." if s.cluster_by else ""),
                  "",
                  "| column | type | unit | frame | nullable | description |",
                  "|---|---|---|---|---|---|"]
        for row in describe(name):
            lines.append(f"| `{row['column']}` | {row['type']} | {row['unit']} | {row['frame']} | "
                         f"{row['nullable']} | {row['doc']} |")
        lines.append("")
    return "\n".join(lines)
