"""The report's tables, built from the study's results as :class:`loopgap.tabular.TableSpec` s.

Each spec holds machine rows (raw numbers, fixed keys: what CSV and JSON get) and says how each column is
displayed (what Markdown, HTML and the terminal get); :mod:`loopgap.tabular` renders it to every format.
Columns flagged ``highlight`` mark their best value (largest |r|) and their worst (smallest).

Tables:

* **Table 1** (the study's layout): metric, |r| with DS, |r| with #collisions, with the bootstrap CIs
  beside them; rows are ``ReportConfig.table1_metrics`` sorted by |r| with DS.
* **NDS ablation**: NDS, every ``NDS-*`` variant, and AP for reference.
* **Inverse-distance comparison**: each ``ID-X`` against its ``X``, with the change in |r|.
* **Distance bins**: |r| per ``@bin`` variant (``AP@0-20m``) beside the metric over all distances.
* **Comparisons**: Williams' test and the bootstrap CI of the difference in |r|.
* **Leave-one-model-out prediction** of DS.
* **All correlations** (every metric, outcome and method) and the route-level view.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from loopgap.config import ReportConfig
from loopgap.pipeline.correlations import CorrelationStudy, ExcludedEpisode, ModelTable
from loopgap.pipeline.metrics.names import (
    ALL,
    UnknownMetricError,
    column_name,
    has_distance_bin,
    metric_family,
    parse_bin,
    parse_column,
    unweighted,
)
from loopgap.report.formatting import display_name, fmt_ci, fmt_num, fmt_p, fmt_r, outcome_label
from loopgap.tabular import Column, TableSpec


def _corr_cells(study: CorrelationStudy, metric: str, outcome: str, method: str | None = None) -> dict[str, Any]:
    """Row fields ``abs_r_<o>``, ``r_<o>``, ``ci_low_<o>``, ``ci_high_<o>``, ``p_<o>``, ``n_<o>``."""
    res = study.get(metric, outcome, method)
    nan = math.nan
    if res is None:
        return {f"abs_r_{outcome}": nan, f"r_{outcome}": nan, f"ci_low_{outcome}": nan,
                f"ci_high_{outcome}": nan, f"p_{outcome}": nan, f"n_{outcome}": 0}  # fmt: skip
    return {
        f"abs_r_{outcome}": res.abs_r,
        f"r_{outcome}": res.r,
        f"ci_low_{outcome}": res.abs_ci_low,
        f"ci_high_{outcome}": res.abs_ci_high,
        f"p_{outcome}": res.pvalue,
        f"n_{outcome}": res.n,
    }


def _metric_columns() -> tuple[Column, ...]:
    return (Column("Metric", ("display",), str, align="left"),)


def _outcome_columns(outcome: str, highlight: bool) -> tuple[Column, ...]:
    label = outcome_label(outcome)
    return (
        Column(f"|r| {label}", (f"abs_r_{outcome}",), fmt_r, highlight=highlight),
        Column(f"95 % CI {label}", (f"ci_low_{outcome}", f"ci_high_{outcome}"), fmt_ci),
    )


def _ci_label(cols: tuple[Column, ...], level: float) -> tuple[Column, ...]:
    """Relabel CI columns for the configured confidence level."""
    pct = f"{level * 100:g} % CI"
    return tuple(replace(c, label=c.label.replace("95 % CI", pct)) for c in cols)


def _level(study: CorrelationStudy) -> float:
    return study.correlations[0].confidence_level if study.correlations else 0.95


def _metric_row(study: CorrelationStudy, metric: str, outcomes: Sequence[str]) -> dict[str, Any]:
    row: dict[str, Any] = {"metric": metric, "display": display_name(metric), "family": metric_family(metric)}
    for o in outcomes:
        row.update(_corr_cells(study, metric, o))
    return row


def table1_classes(study: CorrelationStudy, metrics: Sequence[str]) -> list[str]:
    """The classes whose own whole-range variant of a Table 1 metric is correlated (``AP[car]``: ``car``)."""
    out = set()
    for name in study.metrics():
        try:
            col = parse_column(name)
        except UnknownMetricError:
            continue
        if col.class_name != ALL and col.distance_bin == ALL and col.metric in metrics:
            out.add(col.class_name)
    return sorted(out)


def _variant(study: CorrelationStudy, metric: str, class_name: str, outcome: str) -> str | None:
    """The correlated column of ``metric`` for a class set ("all": the class mean), or None; a metric without
    per-class values (ADE, FDE: the plan is one for all classes) is its own variant for every class set."""
    if class_name != ALL:
        per_class = column_name(metric, class_name, ALL)
        if study.get(per_class, outcome) is not None:
            return per_class
    return metric if study.get(metric, outcome) is not None else None


def table1(study: CorrelationStudy, cfg: ReportConfig | None = None) -> TableSpec:
    """Table 1 in the study's layout: |r| with DS and with #collisions, CIs beside, sorted by |r| with DS.

    The leading columns are of ``ReportConfig.table1_headline``'s class set (the class mean by default, as in
    the study); every other correlated class set (``[metrics] correlated_classes``: car only by default)
    follows with its |r| beside them, so the table shows whether averaging over classes helps or hurts.

    Args:
        study: The study's results.
        cfg: Which metrics and outcomes; defaults if None.

    Returns:
        The table (metrics absent from the study are left out).
    """
    cfg = cfg or ReportConfig()
    o1, o2 = cfg.table1_outcomes
    classes = table1_classes(study, cfg.table1_metrics)
    lead = cfg.table1_headline if cfg.table1_headline in classes else ALL
    others = [c for c in (ALL, *classes) if c != lead]
    rows = []
    for m in cfg.table1_metrics:
        name = _variant(study, m, lead, o1)
        if name is None:
            continue
        row = {**_metric_row(study, name, (o1, o2)), "metric": m, "display": display_name(m), "column": name}
        for c in others:
            for o in (o1, o2):
                other = _variant(study, m, c, o)
                res = study.get(other, o) if other is not None and other != name else None
                row[f"abs_r_{o}[{c}]"] = res.abs_r if res is not None else math.nan
        rows.append(row)
    rows.sort(key=lambda r: -r[f"abs_r_{o1}"] if math.isfinite(r[f"abs_r_{o1}"]) else math.inf)
    method = study.primary_method.capitalize()
    cols = _metric_columns() + _outcome_columns(o1, True) + _outcome_columns(o2, True)
    for c in others:
        cols += tuple(Column(f"|r| {outcome_label(o)} {_class_set(c)}", (f"abs_r_{o}[{c}]",), fmt_r, highlight=True)
                      for o in (o1, o2))
    beside = "; " + ", ".join(f"{_class_set(c)}: the same metric's {_class_set_text(c)} variant" for c in others) \
        if others else ""
    if cfg.table1_headline not in (lead, ALL):
        beside += (f" ([report] table1_headline {cfg.table1_headline!r} has no correlations: add it to [metrics] "
                   "correlated_classes)")
    return TableSpec(
        name="table1",
        title=f"Table 1: {method} correlation between offline metrics and driving outcomes",
        caption=(
            f"Absolute values of {method}'s r over {_n_models(study)} models, as in the study; "
            "bootstrap percentile CIs (models resampled) on the |r| scale. "
            f"Leading columns: the {_class_set_text(lead)} metrics{beside} (ADE and FDE have no class: one "
            "plan for all). Best in green, worst in red (bold and italic in Markdown)."
        ),
        columns=_ci_label(cols, _level(study)),
        rows=tuple(rows),
    )


def _class_set(class_name: str) -> str:
    return "(class mean)" if class_name == ALL else f"({class_name})"


def _class_set_text(class_name: str) -> str:
    return "class-mean" if class_name == ALL else f"{class_name}-only"


def _n_models(study: CorrelationStudy) -> int:
    return max((r.n for r in study.correlations if r.level == "model"), default=0)


def ablation_table(study: CorrelationStudy, cfg: ReportConfig | None = None) -> TableSpec:
    """The NDS ablation: NDS, each ``NDS-*`` variant (a TP term switched off), and AP for reference."""
    cfg = cfg or ReportConfig()
    o1, o2 = cfg.table1_outcomes
    metrics = study.metrics()
    names = [m for m in ("NDS",) if m in metrics]
    # The TP-term ablations only: NDS-devkit / NDS-study are the same NDS under the other weighting.
    names += [m for m in metrics if m.startswith("NDS-no") and not has_distance_bin(m)]
    names += [m for m in ("AP",) if m in metrics]
    rows = [_metric_row(study, m, (o1, o2)) for m in names]
    cols = _metric_columns() + _outcome_columns(o1, True) + _outcome_columns(o2, True)
    return TableSpec(
        name="ablation",
        title="NDS ablation: each TP-error term switched off",
        caption="NDS with one TP term removed (NDS-noX) or all of them (NDS-noTP); AP for reference.",
        columns=_ci_label(cols, _level(study)),
        rows=tuple(rows),
    )


def inverse_distance_table(study: CorrelationStudy, cfg: ReportConfig | None = None) -> TableSpec:
    """Each inverse-distance metric ``ID-X`` beside ``X``, with the change in |r| (ID minus plain)."""
    cfg = cfg or ReportConfig()
    o1, o2 = cfg.table1_outcomes
    metrics = study.metrics()
    rows = []
    for m in metrics:
        plain = unweighted(m)
        if plain is None or has_distance_bin(m) or plain not in metrics:
            continue
        row: dict[str, Any] = {"metric": m, "display": display_name(m), "plain": plain}
        for o in (o1, o2):
            a = study.get(m, o)
            b = study.get(plain, o)
            row[f"abs_r_{o}"] = a.abs_r if a else math.nan
            row[f"abs_r_plain_{o}"] = b.abs_r if b else math.nan
            row[f"delta_{o}"] = row[f"abs_r_{o}"] - row[f"abs_r_plain_{o}"]
            cmp = study.comparison(m, plain, o) or study.comparison(plain, m, o)
            row[f"p_{o}"] = cmp.pvalue if cmp else math.nan
        rows.append(row)
    cols: list[Column] = [Column("Metric", ("display",), str, align="left")]
    for o in (o1, o2):
        lab = outcome_label(o)
        cols += [
            Column(f"|r| {lab}", (f"abs_r_{o}",), fmt_r),
            Column(f"|r| {lab} (plain)", (f"abs_r_plain_{o}",), fmt_r),
            Column(f"Δ|r| {lab}", (f"delta_{o}",), _fmt_delta),
            Column(f"p {lab}", (f"p_{o}",), fmt_p),
        ]
    return TableSpec(
        name="inverse_distance",
        title="Inverse-distance weighting",
        caption=(
            "Each ID-weighted metric against its unweighted version: Δ|r| = |r(ID)| − |r(plain)|; "
            "p is Williams' test of the difference (– where the pair was not compared)."
        ),
        columns=tuple(cols),
        rows=tuple(rows),
    )


def _fmt_delta(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{v:+.3f}"


def _bin_start(label: str) -> float:
    """Numeric start of a distance-bin label such as ``"20-40m"`` (labels that do not parse sort last)."""
    try:
        edges = parse_bin(label)
    except UnknownMetricError:
        return math.inf
    return math.inf if edges is None else edges[0]


def _with_bin(column: str, distance_bin: str) -> str:
    """A whole-range column's breakdown for one distance bin: ``AP[car]`` -> ``AP[car]@0-20m``."""
    col = parse_column(column)
    return column_name(col.metric, col.class_name, distance_bin)


def distance_table(study: CorrelationStudy, cfg: ReportConfig | None = None) -> TableSpec:
    """|r| with the first Table 1 outcome per distance bin: one row per metric that has ``@bin`` variants."""
    cfg = cfg or ReportConfig()
    outcome = cfg.table1_outcomes[0]
    metrics = study.metrics()
    bins: dict[str, list[str]] = {}
    for m in metrics:
        col = parse_column(m)
        if col.distance_bin != ALL:
            bins.setdefault(column_name(col.metric, col.class_name), []).append(col.distance_bin)
    labels = sorted({b for bs in bins.values() for b in bs}, key=lambda b: (_bin_start(b), b))
    rows = []
    for base in bins:
        row: dict[str, Any] = {"metric": base, "display": display_name(base)}
        res = study.get(base, outcome)
        row["abs_r_all"] = res.abs_r if res else math.nan
        for b in labels:
            res = study.get(_with_bin(base, b), outcome)
            row[f"abs_r_{b}"] = res.abs_r if res else math.nan
            row[f"ci_low_{b}"] = res.abs_ci_low if res else math.nan
            row[f"ci_high_{b}"] = res.abs_ci_high if res else math.nan
        rows.append(row)
    lab = outcome_label(outcome)
    cols: list[Column] = [
        Column("Metric", ("display",), str, align="left"),
        Column(f"|r| {lab}, all", ("abs_r_all",), fmt_r),
    ]
    for b in labels:
        cols += [
            Column(f"|r| {lab}, {b}", (f"abs_r_{b}",), fmt_r),
            Column(f"95 % CI, {b}", (f"ci_low_{b}", f"ci_high_{b}"), fmt_ci),
        ]
    return TableSpec(
        name="distance_bins",
        title=f"By distance from the ego: |r| with {lab}",
        caption="Each metric computed only on objects in one distance bin (e.g. AP@0-20m), against the outcome.",
        columns=_ci_label(tuple(cols), _level(study)),
        rows=tuple(rows),
    )


def comparisons_table(study: CorrelationStudy) -> TableSpec:
    """Every computed comparison: |r_A| − |r_B|, its bootstrap CI, Williams' t and p."""
    rows = [c.to_row() for c in study.comparisons]
    cols = (
        Column("Outcome", ("outcome",), outcome_label, align="left"),
        Column("Metric A", ("metric_a",), str, align="left"),
        Column("Metric B", ("metric_b",), str, align="left"),
        Column("|r| A", ("abs_r_a",), fmt_r),
        Column("|r| B", ("abs_r_b",), fmt_r),
        Column("|r| A − |r| B", ("diff_abs_r",), _fmt_delta),
        Column("95 % CI", ("ci_low", "ci_high"), fmt_ci),
        Column("r(A, B)", ("r_ab",), fmt_r),
        Column("Williams t", ("t",), lambda v: fmt_num(v, 3)),
        Column("p", ("pvalue",), fmt_p),
    )
    return TableSpec(
        name="comparisons",
        title="Is one metric more predictive than another?",
        caption=(
            "Williams' t-test for dependent correlations sharing the outcome (Steiger 1980, eq. 3; df = n − 3) "
            "and the paired bootstrap CI of the difference in |r|. Unadjusted for multiple comparisons."
        ),
        columns=_ci_label(cols, _level(study)),
        rows=tuple(rows),
    )


def prediction_table(study: CorrelationStudy, outcome: str = "DS") -> TableSpec:
    """Leave-one-model-out error of a linear fit of the outcome on each metric, best first."""
    rows = [p.to_row() for p in study.predictions if p.outcome == outcome]
    rows.sort(key=lambda r: r["rmse"] if math.isfinite(r["rmse"]) else math.inf)
    cols = (
        Column("Metric", ("metric",), str, align="left"),
        Column("LOO RMSE", ("rmse",), fmt_num),
        Column("LOO MAE", ("mae",), fmt_num),
        Column("RMSE, no metric", ("rmse_baseline",), fmt_num),
        Column("Skill", ("rmse_skill",), fmt_r, highlight=True),
        Column("n", ("n",), fmt_num),
    )
    return TableSpec(
        name=f"prediction_{outcome}",
        title=f"Predicting {outcome_label(outcome)} for an unseen model",
        caption=(
            f"Leave-one-model-out error of the line {outcome_label(outcome)} ~ a + b·metric, against predicting "
            "the mean of the other models; skill = 1 − RMSE / RMSE(no metric)."
        ),
        columns=cols,
        rows=tuple(rows),
    )


def all_correlations_table(study: CorrelationStudy, level: str = "model") -> TableSpec:
    """Every correlation of the study (metric, outcome, method) at one level."""
    src = study.correlations if level == "model" else study.route_correlations
    rows = [r.to_row() for r in src]
    cols = (
        Column("Metric", ("metric",), str, align="left"),
        Column("Outcome", ("outcome",), outcome_label, align="left"),
        Column("Method", ("method",), str, align="left"),
        Column("r", ("r",), fmt_r),
        Column("|r|", ("abs_r",), fmt_r),
        Column("95 % CI of r", ("ci_low", "ci_high"), fmt_ci),
        Column("p", ("pvalue",), fmt_p),
        Column("n", ("n",), fmt_num),
    )
    what = "models" if level == "model" else "(model, route) pairs; p assumes independent pairs"
    return TableSpec(
        name="correlations" if level == "model" else "route_correlations",
        title="All correlations" if level == "model" else "Route-level correlations",
        caption=f"Signed r over {what}; CIs from the bootstrap over models.",
        columns=_ci_label(cols, _level(study)),
        rows=tuple(rows),
    )


def route_agreement_table(study: CorrelationStudy) -> TableSpec:
    """Within-route rank agreement (mean Kendall tau-b across models, per route)."""
    rows = [r.to_row() for r in study.route_agreement]
    cols = (
        Column("Metric", ("metric",), str, align="left"),
        Column("Outcome", ("outcome",), outcome_label, align="left"),
        Column("mean τ", ("mean_tau",), fmt_r),
        Column("95 % CI", ("ci_low", "ci_high"), fmt_ci),
        Column("routes", ("n_routes",), fmt_num),
    )
    return TableSpec(
        name="route_agreement",
        title="Within-route rank agreement",
        caption="Kendall's τ-b between the metric's and the outcome's ranking of the models on each route, "
        "averaged over routes; CI from resampling routes.",
        columns=_ci_label(cols, _level(study)),
        rows=tuple(rows),
    )


def _per_model_columns(rows: Sequence[dict[str, Any]]) -> tuple[Column, ...]:
    """One column per key of the per-model rows: the model's name, then its numbers."""
    keys = list(rows[0]) if rows else ["model"]
    return tuple(Column(k, (k,), (str if k == "model" else fmt_num), align="left" if k == "model" else "right")
                 for k in keys)


def model_table(table: ModelTable) -> TableSpec:
    """The per-model inputs of the correlations."""
    rows = table.to_rows()
    cols = _per_model_columns(rows)
    return TableSpec(
        name="models",
        title="Per-model values",
        caption="Offline metrics and outcomes per model (means over routes; #collisions is a total).",
        columns=cols,
        rows=tuple(rows),
    )


def offline_models_table(table: ModelTable) -> TableSpec:
    """Every model with offline metrics (``model_metrics``' route means), with or without outcomes: the
    outcome columns no model has are left out."""
    drop = {k for k, v in table.online.items() if not np.isfinite(v).any()}
    rows = tuple({k: v for k, v in row.items() if k not in drop} for row in table.to_rows())
    cols = _per_model_columns(rows)
    return TableSpec(
        name="offline_models",
        title="Offline metrics of every model",
        caption="Every model with offline metrics, outcome or not: the means over its routes, as in model_metrics "
        "(route_mean); outcomes where it has them (#collisions is a total).",
        columns=cols,
        rows=rows,
    )


def excluded_table(excluded: Sequence[ExcludedEpisode]) -> TableSpec:
    """The episodes left out of the correlations (incomplete, no outcome), one row each."""
    rows = tuple({"episode_id": e.episode_id, "model": e.model, "route": e.route, "reason": e.reason}
                 for e in excluded)
    cols = tuple(Column(label, (key,), align="left") for label, key in
                 (("episode", "episode_id"), ("model", "model"), ("route", "route"), ("reason", "reason")))
    return TableSpec(name="excluded_episodes", title="Excluded episodes", caption="", columns=cols, rows=rows)
