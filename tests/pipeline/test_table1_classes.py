"""Car-only metrics beside the class means: ``[metrics] correlated_classes`` and Table 1's side-by-side columns.

Oracle: scipy's Pearson r of the per-model vectors read back from ``model_metrics`` (route means, class ``car``,
whole range) against the per-model DS.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import scipy.stats

from loopgap.config import AppConfig, CorrelateConfig, MetricsConfig, ReportConfig
from loopgap.pipeline.runner import RecomputeReport, build_study
from loopgap.report.tables import table1
from loopgap.store import open_store

CFG = AppConfig(correlate=CorrelateConfig(n_resamples=200))  # as the conftest's pipeline_cfg


def _vector(mm: pl.DataFrame, metric: str, class_name: str) -> np.ndarray:
    sub = mm.filter((pl.col("metric") == metric) & (pl.col("class") == class_name)
                    & (pl.col("distance_bin") == "all") & (pl.col("aggregation") == "route_mean"))
    return sub.sort("model")["value"].to_numpy()


def test_car_only_columns_are_correlated_and_shown_beside_the_class_means(
        recomputed: tuple[Path, RecomputeReport]) -> None:
    root = recomputed[0]
    mm = open_store(root).table("model_metrics").collect()
    study = build_study(root, CFG).result
    ds = _vector(mm, "DS", "all")
    rows = {r["metric"]: r for r in table1(study).rows}
    for metric in ("AP", "NDS", "AOS"):
        car = scipy.stats.pearsonr(_vector(mm, metric, "car"), ds).statistic
        mean = scipy.stats.pearsonr(_vector(mm, metric, "all"), ds).statistic
        assert car != pytest.approx(mean, abs=1e-6), "the study's classes differ, so must the two columns"
        assert study.get(f"{metric}[car]", "DS").r == pytest.approx(car, abs=1e-12)
        assert rows[metric]["abs_r_DS"] == pytest.approx(abs(mean), abs=1e-12)
        assert rows[metric]["abs_r_DS[car]"] == pytest.approx(abs(car), abs=1e-12)
        assert rows[metric]["column"] == metric
    # ADE and FDE have no class (one plan for all): nothing beside them.
    assert math.isnan(rows["ADE"]["abs_r_DS[car]"]) and rows["ADE"]["column"] == "ADE"
    assert not any(m.startswith("AP[pedestrian]") for m in study.metrics()), "only the configured classes"

    # Car-only as the headline: the columns swap, and the rows are sorted by the car-only |r|.
    spec = table1(study, ReportConfig(table1_headline="car"))
    swapped = {r["metric"]: r for r in spec.rows}
    assert swapped["AP"]["column"] == "AP[car]"
    assert swapped["AP"]["abs_r_DS"] == rows["AP"]["abs_r_DS[car]"]
    assert swapped["AP"]["abs_r_DS[all]"] == rows["AP"]["abs_r_DS"]
    assert [r["abs_r_DS"] for r in spec.rows] == sorted((r["abs_r_DS"] for r in spec.rows), reverse=True)
    assert "Leading columns: the car-only metrics" in spec.caption
    labels = [c.label for c in spec.columns]
    assert "|r| DS (class mean)" in labels and "|r| #Col. (class mean)" in labels, labels


def test_headline_without_correlations_falls_back_to_the_class_mean(
        recomputed: tuple[Path, RecomputeReport]) -> None:
    study = build_study(recomputed[0], CFG).result
    spec = table1(study, ReportConfig(table1_headline="pedestrian"))
    assert {r["column"] for r in spec.rows} >= {"AP", "NDS"}
    assert "table1_headline 'pedestrian' has no correlations: add it to [metrics] correlated_classes" in spec.caption


def test_correlated_classes_must_be_evaluated() -> None:
    with pytest.raises(ValueError, match="correlated_classes names 'bus', which is not evaluated"):
        MetricsConfig(correlated_classes=("bus",))
    none = dataclasses.replace(MetricsConfig(), correlated_classes=())
    assert none.correlated_classes == ()
