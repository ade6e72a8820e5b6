"""The aggregate stage computes the per-model means once: model_metrics and the correlations' ModelTable agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from loopgap.config import AppConfig
from loopgap.pipeline import stages
from loopgap.pipeline.metrics.names import parse_column
from loopgap.pipeline.runner import RecomputeReport, build_study


def test_group_mean_means_over_valid_values_and_totals_summed_columns() -> None:
    # m0 on r0, r1: AP 0.5 and null (undefined on r1) -> mean over the valid one = 0.5; DS 40, 60 -> 50;
    # collisions 1 + 2 = 3 (total). m1: AP 0.8, 0.6 -> 0.7; DS 90, 70 -> 80; collisions 0 + 0 = 0.
    # m2: AP null on its only route -> null; collisions null -> null (no value, not 0).
    df = pl.DataFrame({
        "model": ["m1", "m0", "m0", "m1", "m2"],
        "route_id": [0, 0, 1, 1, 0],
        "AP": [0.8, 0.5, None, 0.6, None],
        "DS": [90.0, 40.0, 60.0, 70.0, 10.0],
        "collisions": [0.0, 1.0, 2.0, 0.0, None],
    })
    out = stages.group_mean(df, ["model"], ["AP", "DS", "collisions"], order=["route_id"], summed=["collisions"])
    assert out["model"].to_list() == ["m0", "m1", "m2"]
    assert out["AP"].to_list() == [0.5, 0.7, None]
    assert out["DS"].to_list() == [50.0, 80.0, 10.0]
    assert out["collisions"].to_list() == [3.0, 0.0, None]


def test_group_mean_sums_in_row_order() -> None:
    # Pairwise summation (np.add.reduceat from 8 values on) gives another last bit than adding one value after
    # the other; group_mean promises the latter, in ``order``.
    x = np.random.default_rng(3).random(37)
    df = pl.DataFrame({"k": ["a"] * 37, "i": np.arange(37)[::-1], "v": x[::-1]})
    total = 0.0
    for v in x:
        total += v
    assert stages.group_mean(df, ["k"], ["v"], order=["i"])["v"][0] == total / 37


def test_model_table_is_the_wide_view_of_model_metrics(
    recomputed: tuple[Path, RecomputeReport], pipeline_cfg: AppConfig
) -> None:
    store, _ = recomputed
    study = build_study(store, pipeline_cfg)
    models = study.aggregates.models
    rows = pl.from_arrow(study.aggregates.model_metrics)
    assert isinstance(rows, pl.DataFrame)
    rows = rows.filter(pl.col("aggregation") != "pooled")
    for name, values in {**models.offline, **models.online}.items():
        col = parse_column(name)
        got = (rows.filter((pl.col("metric") == col.metric) & (pl.col("class") == col.class_name)
                           & (pl.col("distance_bin") == col.distance_bin))
               .sort("model")["value"].fill_null(np.nan).to_numpy())
        # Bit for bit: the two are one computation, not two that agree to rounding.
        np.testing.assert_array_equal(got, values, err_msg=name)


def test_with_every_outcome_the_evaluated_table_is_the_correlated_one(
    recomputed: tuple[Path, RecomputeReport], pipeline_cfg: AppConfig
) -> None:
    # Every episode has an outcome: the offline means over every complete episode (model_metrics) and those
    # over the episodes with an outcome (the correlations) are one computation, bit for bit.
    agg = build_study(recomputed[0], pipeline_cfg).aggregates
    assert agg.evaluated.models == agg.models.models
    assert agg.evaluated.offline.keys() == agg.models.offline.keys()
    for name, values in agg.models.offline.items():
        np.testing.assert_array_equal(agg.evaluated.offline[name], values, err_msg=name)
    for name, values in agg.models.online.items():
        np.testing.assert_array_equal(agg.evaluated.online[name], values, err_msg=name)
    assert agg.coverage.correlated == agg.coverage.evaluated == 15 and not agg.excluded
