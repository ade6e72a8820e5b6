"""Pipeline stages as pure functions from Arrow/polars tables to Arrow tables (the IO lives in the runner).

Three stages, each a function of its inputs and the configuration only, so a test can call it with
in-memory tables:

* :func:`episode_metrics` - one episode's ground truth, detections and plans -> its ``episode_metrics``
  rows (long format), plus the matches they came from.
* :func:`aggregate` - every episode's metrics and outcomes -> ``model_metrics`` (the mean over each model's
  routes, the study's protocol, and a pooled variant summarised from the concatenated matches), plus the
  per-(model, route) and per-model tables the correlations run over.
* :func:`correlations_table` - a :class:`~loopgap.pipeline.correlations.CorrelationStudy` -> ``correlations`` rows.

Which outcome an episode gets: the one the ``outcome`` view keeps for its (model, route, repetition), by
the precedence rule of :mod:`loopgap.store.views` (a leaderboard record over the log's own
``/episode/outcome``, then the newest ``recorded_at``, then the larger ``source_id``); :func:`choose_outcomes`
runs that view's SQL, so the SQL users see and the aggregates cannot disagree. Which episodes count where
is :mod:`loopgap.pipeline.coverage`'s rule: every complete (not truncated) episode in the offline means of
``model_metrics``, outcome or not (open-loop evaluation); only those with an outcome in the correlations.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import polars as pl
import pyarrow as pa

from loopgap.config import CorrelateConfig, MetricsConfig
from loopgap.pipeline.correlations import CorrelationStudy, ExcludedEpisode, ModelTable, RouteTable
from loopgap.pipeline.coverage import Coverage, coverage, episode_roles
from loopgap.pipeline.match_table import matches_from_table, matches_table, source_rows
from loopgap.pipeline.metrics import (
    BoxSet,
    Matches,
    MetricRow,
    concat_matches,
    encode_classes,
    match_episode,
    plan_rows,
    slice_labels,
    summarize,
)
from loopgap.pipeline.metrics.names import column_name
from loopgap.routes import route_order
from loopgap.store.views import OUTCOME_KEY, outcome_sql

#: Bump when a stage's output would change for the same inputs and configuration; it forces a recompute.
CODE_VERSION = "4"  # 2: bin labels carry their unit ("0-20m"); 3: AP-R11, AOS-R11, NDS-devkit; 4: AP-BEV, AOS-BEV
#: Bump when only the aggregate stage's output changes (its stage version is ``CODE_VERSION.AGGREGATE_VERSION``),
#: so that it reruns without recomputing every episode.
AGGREGATE_VERSION = "1"  # 1: offline means over every complete episode, outcome or not (open-loop evaluation)
#: Online outcomes, as named in the correlations, and the ``outcomes`` column each comes from.
OUTCOME_COLUMNS: Mapping[str, str] = {
    "DS": "driving_score",
    "collisions": "collisions",
    "RC": "route_completion",
    "IS": "infraction_penalty",
}
#: Outcomes aggregated over a model's routes by sum (the study's #collisions is a total); the rest by mean.
SUMMED_OUTCOMES = ("collisions",)


def config_hash(cfg: MetricsConfig) -> str:
    """A short, stable hash of the metric configuration and the stage code version."""
    doc = json.dumps({"code_version": CODE_VERSION, "metrics": dataclasses.asdict(cfg)}, sort_keys=True,
                     default=list)
    return hashlib.sha256(doc.encode()).hexdigest()[:16]


def _boxes(t: pa.Table) -> np.ndarray:
    cols = ("x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad")
    if t.num_rows == 0:
        return np.zeros((0, 7))
    return np.column_stack([t.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in cols])


def _velocity(t: pa.Table) -> np.ndarray:
    if t.num_rows == 0:
        return np.zeros((0, 2))
    # Unknown velocities are nulls in the store; the kernels take NaN.
    return np.column_stack([t.column(c).to_numpy(zero_copy_only=False).astype(np.float64)
                            for c in ("vx_mps", "vy_mps")])


def box_set(t: pa.Table, cfg: MetricsConfig, *, scored: bool) -> BoxSet:
    """A ground-truth or detection table of one episode as the kernels' :class:`BoxSet`."""
    frames = t.column("frame_idx").to_numpy().astype(np.int64) if t.num_rows else np.zeros(0, np.int64)
    classes = encode_classes(t.column("class").to_pylist(), cfg) if t.num_rows else np.zeros(0, np.int64)
    score = t.column("score").to_numpy().astype(np.float64) if scored and t.num_rows else None
    return BoxSet.create(frames, classes, _boxes(t), _velocity(t), score if scored else None)


def plans(waypoints: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The two plans of every frame as ``(F, K, 2)`` arrays and the ``(F,)`` frames that have both.

    Returns:
        ``(plan given perception, plan given ground truth, valid)``, or None when the episode logged no plans.
    """
    if waypoints.num_rows == 0:
        return None
    table = pl.from_arrow(waypoints)
    assert isinstance(table, pl.DataFrame)
    df = table.select("frame_idx", "given", "waypoint_idx", "x_m", "y_m")
    frames = np.unique(df["frame_idx"].to_numpy())
    k = int(df["waypoint_idx"].max()) + 1  # type: ignore[arg-type]
    out = {}
    have = {}
    for given in ("perception", "ground_truth"):
        part = df.filter(pl.col("given") == given)
        arr = np.full((frames.size, k, 2), np.nan)
        fi = np.searchsorted(frames, part["frame_idx"].to_numpy())
        wi = part["waypoint_idx"].to_numpy()
        arr[fi, wi, 0] = part["x_m"].to_numpy()
        arr[fi, wi, 1] = part["y_m"].to_numpy()
        out[given] = arr
        have[given] = np.isin(frames, part["frame_idx"].unique().to_numpy())
    if not have["perception"].any() or not have["ground_truth"].any():
        return None
    # Frames where either plan is missing are masked, not zero (a missing plan is no evidence of a good one).
    valid = have["perception"] & have["ground_truth"]
    return out["perception"], out["ground_truth"], valid


def _metric_rows(rows: Sequence[MetricRow], *, episode_id: str, model: str, route_id: str,
                 cfg: MetricsConfig) -> pa.Table:
    """Kernel rows as ``episode_metrics`` rows (NaN stored as null)."""
    n = len(rows)
    return pa.table({
        "episode_id": [episode_id] * n,
        "model": [model] * n,
        "route_id": pa.array([route_id] * n, pa.string()),
        "metric": [r.metric for r in rows],
        "class": [r.class_name for r in rows],
        "distance_bin": [r.distance_bin for r in rows],
        "value": pa.array([r.value if np.isfinite(r.value) else None for r in rows], pa.float64()),
        "config_hash": [config_hash(cfg)] * n,
    })


def match_stage(*, episode_id: str, model: str, route_id: str, ground_truth: pa.Table, detections: pa.Table,
                cfg: MetricsConfig) -> pa.Table:
    """The ``match`` stage: one episode's ground truth and detections -> its ``matches`` rows.

    The rows hold the kernel's evidence (:func:`~loopgap.pipeline.metrics.match_episode`) and where each box
    is in the episode's tables (:mod:`loopgap.pipeline.match_table`).
    """
    gt = box_set(ground_truth, cfg, scored=False)
    det = box_set(detections, cfg, scored=True)
    m = match_episode(gt, det, cfg=cfg)
    gt_rows = source_rows(gt, m.gt, cfg)
    ids = ground_truth.column("id").to_numpy().astype(np.int64) if ground_truth.num_rows else np.zeros(0, np.int64)
    return matches_table(m, episode_id=episode_id, model=model, route_id=route_id, config_hash=config_hash(cfg),
                         det_rows=source_rows(det, m.det, cfg), gt_rows=gt_rows, gt_ids=ids[gt_rows], cfg=cfg)


def stored_matches(rows: pa.Table, cfg: MetricsConfig) -> Matches:
    """One episode's ``matches`` rows back as the kernel's :class:`Matches` (for ``summarize``)."""
    return matches_from_table(rows, slices=slice_labels(cfg), classes=tuple(cfg.classes))


def metrics_stage(*, episode_id: str, model: str, route_id: str, matches: pa.Table, waypoints: pa.Table,
                  cfg: MetricsConfig) -> pa.Table:
    """The ``episode_metrics`` stage: one episode's matches and plans -> its ``episode_metrics`` rows.

    The same rows as ``evaluate_episode`` gives (the detection summary, then ADE and FDE when the episode logged
    both plans), summarised from the stored matches.
    """
    rows = list(summarize(stored_matches(matches, cfg), cfg=cfg).rows)
    p = plans(waypoints)
    if p is not None:
        rows.extend(plan_rows(p[0], p[1], p[2]))
    return _metric_rows(rows, episode_id=episode_id, model=model, route_id=route_id, cfg=cfg)


def _column_names(df: pl.DataFrame) -> pl.Series:
    """The correlation column of every (metric, class, distance_bin) row of ``df``, as
    :func:`~loopgap.pipeline.metrics.names.column_name` spells it (``AP``, ``AP@0-20m``, ``AP[car]``).

    Raises:
        UnknownMetricError: A row's metric or bin is not registered.
    """
    keys = df.select(pl.concat_str(["metric", "class", "distance_bin"], separator="\x1f").alias("column"))["column"]
    spelled = {k: column_name(*k.split("\x1f")) for k in keys.unique().to_list()}
    return keys.replace_strict(spelled, return_dtype=pl.String)


@dataclass(frozen=True, kw_only=True)
class Aggregates:
    """The output of :func:`aggregate`.

    Attributes:
        model_metrics: ``model_metrics`` rows.
        models: One row per model with outcomes (the correlations' input).
        routes: One row per (model, route), repetitions averaged (the route-level view's input).
        excluded: Episodes left out of the correlations and why.
        evaluated: One row per model with offline metrics, outcome or not: the wide view of the offline
            ``route_mean`` rows of ``model_metrics``, with the model's outcomes (NaN where it has none).
        coverage: How many episodes and models each part rests on.
    """

    model_metrics: pa.Table
    models: ModelTable
    routes: RouteTable
    excluded: tuple[ExcludedEpisode, ...]
    evaluated: ModelTable
    coverage: Coverage


def choose_outcomes(outcomes: pl.DataFrame) -> pl.DataFrame:
    """One outcome per (model, route, repetition), chosen by the ``outcome`` view's own SQL.

    The view (:func:`loopgap.store.views.outcome_sql`) runs in an in-memory DuckDB over these rows: one
    definition of the precedence rule, which ``select * from outcome`` shows users.

    Args:
        outcomes: Rows with the ``outcomes`` columns.

    Returns:
        The rows that count, with the input's columns and dtypes, plus ``source`` (the winner's origin) and
        ``candidates`` (rows of its key), sorted by model, route and repetition.
    """
    import duckdb

    con = duckdb.connect()
    try:
        con.register("_outcomes", outcomes.to_arrow())
        chosen = con.sql(f"SELECT * FROM ({outcome_sql('_outcomes')}) "
                         f"ORDER BY {', '.join(OUTCOME_KEY)}").arrow()
    finally:
        con.close()
    return pl.DataFrame(chosen).cast(pl.Schema({**outcomes.schema, "source": pl.String(),
                                                "candidates": pl.Int64()}))


def roles_of(episodes: pl.DataFrame, outcomes: pl.DataFrame) -> pl.DataFrame:
    """:func:`~loopgap.pipeline.coverage.episode_roles` of the ``episodes`` and ``outcomes`` tables, each
    episode with the outcome the ``outcome`` view gives it (:func:`choose_outcomes`)."""
    chosen = choose_outcomes(outcomes).select(*OUTCOME_KEY, *OUTCOME_COLUMNS.values())
    return episode_roles(episodes, chosen)


#: The metrics a configured class slice (``[metrics] correlated_classes``) is correlated for: the headline
#: detection metrics of Table 1 and of the summary figure, and their inverse-distance variants.
CLASS_CORRELATED_METRICS = ("AP", "AOS", "NDS", "ID-AP", "ID-NDS")


def aggregate(
    *,
    episodes: pl.DataFrame,
    episode_rows: pl.DataFrame,
    outcomes: pl.DataFrame,
    matches: Mapping[str, Matches],
    cfg: MetricsConfig,
    correlated: Sequence[tuple[str, str]] = (("all", "all"),),
) -> Aggregates:
    """Per-model aggregates and the correlation inputs.

    The offline means (``route_mean`` and ``pooled`` rows) are over every complete episode with metrics,
    outcome or not; the outcome rows, the per-model table and the per-route table the correlations run over
    are over the episodes with an outcome only (:func:`episode_roles`). Where every complete episode has
    an outcome the two sets are one, and the per-model table is the wide view of ``model_metrics`` bit for
    bit; a model with some routes lacking an outcome is correlated over the routes that have one, while its
    offline means in ``model_metrics`` are over all its routes.

    Args:
        episodes: The ``episodes`` table.
        episode_rows: The ``episode_metrics`` table (current configuration only).
        outcomes: The ``outcomes`` table.
        matches: Matches per episode id, for the pooled variant.
        cfg: The metric configuration (for the pooled summary).
        correlated: The (class, distance bin) slices that become correlation columns. Distance bins of the
            class mean are always added.

    Returns:
        ``model_metrics`` rows, the per-model and per-route tables, the excluded episodes, the per-model
        offline table of every evaluated model and the coverage.
    """
    roles = roles_of(episodes, outcomes)
    excluded = tuple(ExcludedEpisode(episode_id=row["episode_id"], model=row["model"], route=str(row["route_id"]),
                                     reason=row["reason"])
                     for row in roles.filter(~pl.col("correlated")).sort(["model", *route_order(), "repetition"])
                     .iter_rows(named=True))
    usable_ids = roles.filter(pl.col("correlated"))["episode_id"].to_list()
    complete_ids = roles.filter(pl.col("complete"))["episode_id"].to_list()
    usable = roles.filter(pl.col("correlated"))
    chash = config_hash(cfg)

    # Route-level table: per (model, route), the mean over repetitions of every metric column and outcome.
    # Correlation columns: the class mean over the whole range and per distance bin, plus configured slices.
    slices = [f"{c}|{b}" for c, b in correlated]
    named = episode_rows.with_columns(_column_names(episode_rows),
                                      (pl.col("class") + "|" + pl.col("distance_bin")).alias("_slice"))
    long = named.filter(pl.col("episode_id").is_in(usable_ids))
    # A configured class slice brings the headline metrics only: every metric per class would add a column for
    # each (and the correlation stage's time grows with the columns: +45 % correlations for cars alone).
    columns = (pl.col("class") == "all") | (pl.col("_slice").is_in(slices)
                                            & pl.col("metric").is_in(CLASS_CORRELATED_METRICS))
    keep = long.filter(columns)
    per_ep = keep.pivot(on="column", index="episode_id", values="value", aggregate_function="first")
    per_ep = per_ep.join(usable.select("episode_id", "model", "route_id", *OUTCOME_COLUMNS.values()),
                         on="episode_id", how="inner")
    metric_cols = sorted(c for c in per_ep.columns
                         if c not in {"episode_id", "model", "route_id", *OUTCOME_COLUMNS.values()})
    per_route = group_mean(per_ep, ["model", "route_id"], [*metric_cols, *OUTCOME_COLUMNS.values()],
                           order=["episode_id"])
    routes = RouteTable(
        models=tuple(per_route["model"].to_list()),
        routes=tuple(str(r) for r in per_route["route_id"].to_list()),
        offline={c: per_route[c].to_numpy().astype(np.float64) for c in metric_cols},
        online={name: per_route[col].to_numpy().astype(np.float64) for name, col in OUTCOME_COLUMNS.items()},
    )

    # Per-model values, each computed once: every (metric, class, bin) as the mean over routes of the
    # per-route mean over repetitions, the outcomes likewise (collisions summed). The correlations' ModelTable
    # is the wide view of the means over the episodes with outcomes; model_metrics stores the means over
    # every complete episode (the same rows where every complete episode has an outcome), with the pooled
    # variant.
    model_outcomes = group_mean(per_route, ["model"], list(OUTCOME_COLUMNS.values()), order=["route_id"],
                                summed=[OUTCOME_COLUMNS[name] for name in SUMMED_OUTCOMES])
    models = _model_table(_route_means(long), model_outcomes, metric_cols)
    evaluated_long = named.filter(pl.col("episode_id").is_in(complete_ids))
    mean_rows = _route_means(evaluated_long)
    evaluated_cols = sorted(evaluated_long.filter(columns)["column"].unique().to_list())
    evaluated_models = mean_rows.select("model").unique().sort("model")
    evaluated = _model_table(mean_rows, evaluated_models.join(model_outcomes, on="model", how="left"),
                             evaluated_cols)
    outcome_rows = pl.DataFrame({
        "model": list(models.models) * len(OUTCOME_COLUMNS),
        "metric": [name for name in OUTCOME_COLUMNS for _ in models.models],
        "class": "all", "distance_bin": "all",
        "value": np.concatenate([models.online[name] for name in OUTCOME_COLUMNS]) if models.models else [],
        "aggregation": [("route_sum" if name in SUMMED_OUTCOMES else "route_mean")
                        for name in OUTCOME_COLUMNS for _ in models.models],
    }, schema_overrides={"model": pl.String, "metric": pl.String, "value": pl.Float64, "aggregation": pl.String})
    evaluated_eps = roles.filter(pl.col("complete"))
    pooled = _pooled_rows(evaluated_eps, matches, cfg)
    # n_routes and n_episodes: what each row is a mean over (the outcome rows: the routes with an outcome).
    offline = pl.concat([mean_rows.select(outcome_rows.columns), pooled.select(outcome_rows.columns)],
                        how="vertical_relaxed").join(_counts(evaluated_long), on="model", how="left")
    online = outcome_rows.join(_counts(per_ep), on="model", how="left")
    rows = pl.concat([offline, online], how="vertical_relaxed").with_columns(
        pl.col("value").fill_nan(None), pl.lit(chash).alias("config_hash"),
        pl.col("n_routes").fill_null(0).cast(pl.Int64), pl.col("n_episodes").fill_null(0).cast(pl.Int64))
    rows = rows.sort("model", "aggregation", "metric", "class", "distance_bin")
    cov = coverage(roles, episode_rows["episode_id"].unique().to_list())
    return Aggregates(model_metrics=rows.to_arrow(), models=models, routes=routes, excluded=excluded,
                      evaluated=evaluated, coverage=cov)


def _route_means(long: pl.DataFrame) -> pl.DataFrame:
    """Per (model, metric, class, bin), the mean over routes of the per-route mean over repetitions
    (``aggregation = 'route_mean'``)."""
    route_long = group_mean(long, ["model", "route_id", "metric", "class", "distance_bin"], ["value"],
                            order=["episode_id"])
    return (group_mean(route_long, ["model", "metric", "class", "distance_bin"], ["value"], order=["route_id"])
            .with_columns(pl.lit("route_mean").alias("aggregation")))


def _counts(rows: pl.DataFrame) -> pl.DataFrame:
    """Per model, the routes and episodes of ``rows`` (``episode_id``, ``model``, ``route_id`` columns)."""
    return rows.group_by("model").agg(pl.col("route_id").n_unique().alias("n_routes").cast(pl.Int64),
                                      pl.col("episode_id").n_unique().alias("n_episodes").cast(pl.Int64))


def group_mean(df: pl.DataFrame, keys: Sequence[str], values: Sequence[str], order: Sequence[str], *,
               summed: Collection[str] = ()) -> pl.DataFrame:
    """The mean of each ``values`` column per ``keys`` group, nulls skipped (polars' ``mean`` semantics).

    A polars ``group_by(...).mean()`` sums each group in whatever order its threads met the rows, so the
    last bit of a mean changed from run to run (2.2e-16 in 69 of 2,916 ``model_metrics`` rows). Here the
    rows are sorted by ``keys`` then ``order`` (which must make the order total) and each group is summed
    one row after the other in that order (``np.bincount``; ``np.add.reduceat`` sums pairwise from 8 rows
    on), so the result is byte-identical across runs, thread counts and ``--jobs``.

    Args:
        df: The rows.
        keys: The group columns.
        values: The columns to average.
        order: Columns that order the rows within a group.
        summed: Columns of ``values`` to total instead (#collisions); null where a group has no value.

    Returns one row per group, sorted by ``keys``, with the ``keys`` and ``values`` columns (Float64).
    """
    if df.height == 0:
        return pl.DataFrame({**{k: df[k] for k in keys}, **{v: pl.Series(v, [], pl.Float64) for v in values}})
    df = df.sort([*keys, *order], maintain_order=True)
    first = df.select(pl.struct(list(keys)).is_first_distinct()).to_series().to_numpy()
    starts = np.flatnonzero(first)
    group = np.cumsum(first) - 1
    out = {k: df[k].gather(starts) for k in keys}
    for col in values:
        v = df[col].cast(pl.Float64)
        valid = v.is_not_null().to_numpy()
        x = np.where(valid, v.fill_null(0.0).to_numpy(), 0.0)
        n = np.bincount(group, weights=valid, minlength=starts.size)
        total = np.bincount(group, weights=x, minlength=starts.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = total if col in summed else total / n
        series = pl.Series(col, mean, pl.Float64)
        empty = np.flatnonzero(n == 0)
        out[col] = series.scatter(empty, None) if empty.size else series
    return pl.DataFrame(out)


def _model_table(mean_rows: pl.DataFrame, outcomes: pl.DataFrame, columns: Sequence[str]) -> ModelTable:
    """The correlations' per-model table: the ``columns`` of the per-model rows, wide, and the outcomes."""
    wide = (mean_rows.with_columns(_column_names(mean_rows)).filter(pl.col("column").is_in(list(columns)))
            .pivot(on="column", index="model", values="value", aggregate_function="first"))
    wide = outcomes.select("model").join(wide, on="model", how="left", maintain_order="left")
    nan = np.full(wide.height, np.nan)
    return ModelTable(
        models=tuple(wide["model"].to_list()),
        offline={c: wide[c].to_numpy().astype(np.float64) if c in wide.columns else nan for c in columns},
        online={name: outcomes[col].to_numpy().astype(np.float64) for name, col in OUTCOME_COLUMNS.items()},
    )


def _pooled_rows(usable: pl.DataFrame, matches: Mapping[str, Matches], cfg: MetricsConfig) -> pl.DataFrame:
    """Per model, every detection metric summarised over the concatenation of its episodes' matches."""
    out: list[dict[str, object]] = []
    for model in sorted(usable["model"].unique().to_list()):
        # In episode id order, not the table's row order: that follows the files (a pack holds its episodes in
        # id order, but a loose part sorts before the pack), and the pooled sums would differ in the last bit.
        ids = sorted(i for i in usable.filter(pl.col("model") == model)["episode_id"].to_list() if i in matches)
        if not ids:
            continue
        summary = summarize(concat_matches([matches[i] for i in ids]), cfg=cfg)
        out.extend({"model": model, "metric": r.metric, "class": r.class_name, "distance_bin": r.distance_bin,
                    "value": float(r.value), "aggregation": "pooled"} for r in summary.rows)
    schema = {"model": pl.String, "metric": pl.String, "class": pl.String, "distance_bin": pl.String,
              "value": pl.Float64, "aggregation": pl.String}
    return pl.DataFrame(out, schema=schema)


def correlations_table(study: CorrelationStudy, cfg: CorrelateConfig, chash: str) -> pa.Table:
    """``correlations`` rows from a study (model level and route level)."""
    rows = [*study.correlations, *study.route_correlations]

    def clean(v: float) -> float | None:
        return float(v) if v is not None and np.isfinite(v) else None
    return pa.table({
        "metric": [r.metric for r in rows],
        "outcome": [r.outcome for r in rows],
        "method": [r.method for r in rows],
        "level": [r.level for r in rows],
        "r": pa.array([clean(r.r) for r in rows], pa.float64()),
        "abs_r": pa.array([clean(r.abs_r) for r in rows], pa.float64()),
        "pvalue": pa.array([clean(r.pvalue) for r in rows], pa.float64()),
        "ci_low": pa.array([clean(r.ci_low) for r in rows], pa.float64()),
        "ci_high": pa.array([clean(r.ci_high) for r in rows], pa.float64()),
        "n": pa.array([int(r.n) for r in rows], pa.int64()),
        "n_boot": pa.array([int(r.n_boot) for r in rows], pa.int64()),
        "config_hash": [chash] * len(rows),
    })
