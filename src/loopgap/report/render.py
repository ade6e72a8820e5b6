"""Write the whole report into a directory: tables (MD, CSV, JSON, HTML), figures (PNG, SVG), one page.

Layout of ``out_dir``::

    report.html                      self-contained page (figures embedded), findings paragraph
    table1.{md,csv,json,html}        Table 1 in the study's layout, CIs beside
    ablation.{md,csv,json,html}      NDS ablation
    inverse_distance.{...}           ID-X against X
    distance_bins.{...}              |r| per distance bin (only when @bin metrics exist)
    comparisons.{...}                Williams' test and the bootstrap CI of the difference in |r|
    prediction_DS.{...}              leave-one-model-out error of a linear fit of DS
    correlations.{...}               every metric x outcome x method
    route_correlations.{...}, route_agreement.{...}   only when the route-level view was computed
    models.{...}                     the per-model inputs
    offline_models.{...}             every model with offline metrics, only when some have no outcome
    excluded.csv                     episodes left out of the correlations

Without correlations (no outcomes: open-loop evaluation, or too few models with one),
:func:`render_offline_report` writes ``report.html``, ``model_metrics.{...}`` (the headline metrics per model),
``offline_models.{...}`` (every column) and ``excluded.csv``.
    figures/correlation_summary.*, figures/correlation_summary_all.*, figures/summary_bars.*,
    figures/scatter_grid.*, figures/scatter/<metric>.* (metrics without a distance bin)
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from matplotlib.figure import Figure

from loopgap.config import CorrelateConfig, ReportConfig
from loopgap.pipeline.correlations import CorrelationStudy, ExcludedEpisode, ModelTable
from loopgap.pipeline.coverage import Coverage
from loopgap.pipeline.metrics.names import has_distance_bin
from loopgap.report import figures as figs
from loopgap.report.findings import findings, open_loop_findings
from loopgap.report.html import EmbeddedFigure, render_page
from loopgap.report.tables import (
    ablation_table,
    all_correlations_table,
    comparisons_table,
    distance_table,
    excluded_table,
    inverse_distance_table,
    model_table,
    offline_models_table,
    prediction_table,
    route_agreement_table,
    table1,
)
from loopgap.report.terminal import model_metrics_table
from loopgap.tabular import TableSpec, to_csv, to_html_page, to_json, to_markdown


@dataclass(frozen=True)
class ReportFiles:
    """What :func:`render_report` wrote.

    Attributes:
        out_dir: The output directory.
        html: The report page.
        tables: Table name -> its files (md, csv, json, html).
        figures: Figure name -> its files (one per format).
        findings: The findings sentences (also on the page).
    """

    out_dir: Path
    html: Path
    tables: dict[str, list[Path]] = field(default_factory=dict)
    figures: dict[str, list[Path]] = field(default_factory=dict)
    findings: tuple[str, ...] = ()


def _safe_name(metric: str) -> str:
    """A file name for a metric: ``AP@0-20m`` -> ``AP_at_0-20m``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", metric.replace("@", "_at_"))


def _write_table(t: TableSpec, out_dir: Path) -> list[Path]:
    paths = []
    for suffix, content in (
        (".md", to_markdown(t)),
        (".csv", to_csv(t)),
        (".json", to_json(t)),
        (".html", to_html_page(t)),
    ):
        path = out_dir / f"{t.name}{suffix}"
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content, encoding="utf-8")
        paths.append(path)
    return paths


def _png_bytes(fig: Figure, dpi: int) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def _key_comparisons(study: CorrelationStudy, cfg: ReportConfig) -> TableSpec:
    """The comparisons a reader looks for first: on Table 1's outcomes, against AP and the runner-up."""
    full = comparisons_table(study)
    keep = []
    for row in full.rows:
        if row["outcome"] not in cfg.table1_outcomes:
            continue
        ranked = [r.metric for r in study.ranking(row["outcome"]) if not has_distance_bin(r.metric)]
        runner_up = ranked[1] if len(ranked) > 1 else None
        if "AP" in (row["metric_a"], row["metric_b"]) or row["metric_b"] == runner_up:
            keep.append(row)
    return TableSpec(
        name="key_comparisons",
        title="Key comparisons: is the difference in |r| real?",
        caption=full.caption + " All pairs are under 'All numbers'.",
        columns=full.columns,
        rows=tuple(keep),
    )


def _notes(study: CorrelationStudy, ccfg: CorrelateConfig | None) -> list[str]:
    level = study.correlations[0].confidence_level if study.correlations else 0.95
    boot = (
        f"{ccfg.n_resamples} bootstrap resamples of the models (seed {ccfg.seed})"
        if ccfg
        else "bootstrap resamples of the models"
    )
    return [
        "Each point is one model: every metric is the mean over the model's routes, DS the mean driving "
        "score, #collisions the total. |r| is the absolute correlation over models, as the study reports it; "
        "TP errors, ADE/FDE and #collisions are lower-is-better, so their signed r is negative when they "
        "agree with DS.",
        f"Confidence intervals are {level * 100:g} % percentile intervals from {boot}; on the |r| scale they are "
        "the interval of sign(r)·ρ. With about 16 models they are wide (for r = 0.85 the Fisher-z interval "
        "is [0.61, 0.95]), so rankings that differ by a few hundredths are not evidence.",
        "Williams' test (Steiger 1980, eq. 3) asks whether two metrics correlate differently with the same "
        "outcome, taking into account that the metrics correlate with each other. The 'best' metric is "
        "chosen on the same data and the p-values are not adjusted for multiple comparisons: treat them "
        "as screening. See docs/report.md for the full reading guide.",
    ]


def render_report(
    table: ModelTable,
    study: CorrelationStudy,
    out_dir: str | Path,
    cfg: ReportConfig | None = None,
    *,
    excluded: Sequence[ExcludedEpisode] = (),
    correlate_cfg: CorrelateConfig | None = None,
    stale: Sequence[str] = (),
    evaluated: ModelTable | None = None,
) -> ReportFiles:
    """Write every table, figure and the HTML page.

    Args:
        table: The per-model table the study was computed from.
        study: :func:`loopgap.pipeline.correlations.run_study`'s result on ``table``.
        out_dir: Output directory (created; existing report files are overwritten).
        cfg: Report configuration.
        excluded: Episodes left out of the correlations (incomplete, no outcome), for the note.
        correlate_cfg: The configuration the study ran with, quoted in the page's notes.
        stale: What the store's recompute plan says is out of date, one phrase each
            (:func:`loopgap.pipeline.plan.stale_lines`); the page opens with a banner when there is any.
        evaluated: Every model with offline metrics (``Aggregates.evaluated``); those not in ``table`` (no
            outcome) are named in the findings and listed in ``offline_models``.

    Returns:
        The paths written.
    """
    cfg = cfg or ReportConfig()
    offline_only = [m for m in evaluated.models if m not in table.models] if evaluated is not None else []
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig_dir = out / "figures"
    o1, o2 = cfg.table1_outcomes

    t1 = table1(study, cfg)
    main = [t1, ablation_table(study, cfg), inverse_distance_table(study, cfg)]
    distance = distance_table(study, cfg)
    if distance.rows:
        main.append(distance)
    main += [_key_comparisons(study, cfg), prediction_table(study, o1)]
    details = [comparisons_table(study), all_correlations_table(study, "model")]
    if study.route_correlations:
        details.append(all_correlations_table(study, "route"))
    if study.route_agreement:
        details.append(route_agreement_table(study))
    details.append(model_table(table))
    if offline_only:
        assert evaluated is not None
        details.append(offline_models_table(evaluated))

    written_tables = {t.name: _write_table(t, out) for t in (*main, *details)}
    (out / "excluded.csv").write_text(to_csv(excluded_table(excluded)), encoding="utf-8")

    summary = figs.summary_metrics(study, cfg)
    all_metrics = [m for m in study.metrics() if not has_distance_bin(m)]
    figure_specs: list[tuple[str, Figure, str, bool]] = [
        (
            "correlation_summary",
            figs.correlation_summary_figure(study, cfg),
            f"Correlation summary: |r| with {o1} against |r| with {o2}; circles AP/NDS family, triangles "
            "inverse-distance weighted, stars planner-centric; whiskers are the bootstrap CIs.",
            True,
        ),
        (
            "summary_bars",
            figs.summary_bar_figure(study, cfg),
            f"|r| with {o1} and {o2} per metric, with bootstrap CIs.",
            True,
        ),
        (
            "forest",
            figs.forest_figure(study, all_metrics, cfg.table1_outcomes),
            "Every metric (ablations, TP errors and inverse-distance variants included): |r| with its "
            "bootstrap CI, per outcome.",
            True,
        ),
        (
            "scatter_grid",
            figs.scatter_grid_figure(table, study, summary, o1),
            f"Per model, each summary metric against {o1} with the least-squares line.",
            True,
        ),
    ]
    written_figs: dict[str, list[Path]] = {}
    embedded = []
    for name, fig, caption, embed in figure_specs:
        written_figs[name] = figs.save_figure(fig, fig_dir / name, cfg.figure_formats, cfg.figure_dpi)
        if embed:
            # The page embeds the PNG just written, when there is one, instead of drawing the figure again.
            png = next((p for p in written_figs[name] if p.suffix == ".png"), None)
            data = png.read_bytes() if png is not None else _png_bytes(fig, cfg.figure_dpi)
            embedded.append(EmbeddedFigure(name, data, caption))
    # One scatter per metric, distance-bin variants excepted (they are in the distance table; with three
    # bins they would quadruple the files).
    for metric in table.offline:
        if o1 not in table.online:
            break
        if has_distance_bin(metric):
            continue
        fig = figs.scatter_figure(table, study, metric, o1)
        written_figs[f"scatter/{metric}"] = figs.save_figure(
            fig, fig_dir / "scatter" / _safe_name(metric), cfg.figure_formats, cfg.figure_dpi
        )

    sentences = findings(study, cfg, excluded, offline_only)
    n = max((r.n for r in study.correlations), default=0)
    level = study.correlations[0].confidence_level if study.correlations else 0.95
    meta = f"{n} models · {study.primary_method.capitalize()} correlations · {level * 100:g} % bootstrap CIs"
    if correlate_cfg is not None:
        meta += f" ({correlate_cfg.n_resamples} resamples, seed {correlate_cfg.seed})"
    page = render_page(
        title="Which offline metric predicts driving?",
        meta=meta,
        findings=sentences,
        main_tables=main,
        figures=embedded,
        detail_tables=details,
        excluded=excluded,
        notes=_notes(study, correlate_cfg),
        stale=stale,
    )
    html_path = out / "report.html"
    html_path.write_text(page, encoding="utf-8")
    return ReportFiles(out, html_path, written_tables, written_figs, tuple(sentences))


def render_offline_report(
    evaluated: ModelTable,
    coverage: Coverage,
    out_dir: str | Path,
    *,
    min_models: int,
    excluded: Sequence[ExcludedEpisode] = (),
    stale: Sequence[str] = (),
) -> ReportFiles:
    """The report of a store without correlations: why there are none, and the offline metrics per model.

    Args:
        evaluated: Every model with offline metrics (``Aggregates.evaluated``).
        coverage: What the aggregates rest on (``Aggregates.coverage``).
        out_dir: Output directory (created; existing files of the same names are overwritten).
        min_models: The fewest models with outcomes the correlations need.
        excluded: Episodes left out of the correlations.
        stale: What the store's recompute plan says is out of date (a banner atop the page).

    Returns:
        The paths written (no figures).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    headline = model_metrics_table(evaluated)
    full = offline_models_table(evaluated)
    written = {t.name: _write_table(t, out) for t in (headline, full)}
    (out / "excluded.csv").write_text(to_csv(excluded_table(excluded)), encoding="utf-8")
    sentences = open_loop_findings(coverage, min_models)
    kind = "open-loop evaluation" if coverage.open_loop else f"outcomes for {coverage.models_correlated} model(s)"
    page = render_page(
        title="Offline metrics per model",
        meta=f"{coverage.models} models · {coverage.evaluated} episodes · {kind}: no correlations",
        findings=sentences,
        findings_title="No correlations",
        main_tables=[headline],
        figures=[],
        detail_tables=[full],
        excluded=excluded,
        notes=[
            "Each value is the mean over the model's routes of the per-route value (repetitions of a route "
            "averaged first), over every complete episode: truncated logs are left out, an episode without an "
            "outcome counts. model_metrics also holds every class and distance bin, and the pooled variant "
            "(all the model's matches at once): loopgap query --name model_metrics_wide -p aggregation=pooled.",
            f"The correlations need a driving outcome for at least {min_models} models: each log's "
            "/episode/outcome, or a CARLA leaderboard results.json ingested beside the logs (docs/ingest.md). "
            "Episodes without one are listed under Excluded episodes.",
            "See docs/report.md for the full reading guide and docs/pipeline.md for which episodes count.",
        ],
        stale=stale,
    )
    html_path = out / "report.html"
    html_path.write_text(page, encoding="utf-8")
    return ReportFiles(out, html_path, written, {}, tuple(sentences))
