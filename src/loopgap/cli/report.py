"""``loopgap report``: Table 1, the ablation and inverse-distance tables, figures and one HTML page."""

from __future__ import annotations

from pathlib import Path

import click

from loopgap.cli._common import loaded_config, make_console


@click.command(name="report")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.option("--out", "out", default=None, type=click.Path(file_okay=False),
              help="Output directory (default: <store>/report).")
@click.pass_context
def command(ctx: click.Context, store: str | None, out: str | None) -> None:
    """Write the study's report from the store and print Table 1.

    Needs `loopgap recompute` first; when the store has changed since (new episodes or outcomes, a
    configuration change), it says so on stderr and in a banner atop the report. A store whose
    episodes have no outcomes (open-loop evaluation) gets the offline metrics per model and a
    page saying why there are no correlations. Writes Table 1
    (metric, |r| with DS, |r| with #collisions) in Markdown, CSV, JSON and HTML with bootstrap CIs,
    the NDS ablation and inverse-distance tables, the figures (PNG and SVG) and report.html, a
    self-contained page with a findings paragraph.

    \b
    Example:
      loopgap report --store loopgap-store --out report/
      xdg-open report/report.html
    """
    # Imported here, not at module level: `loopgap --help` should not pay for torch and matplotlib.
    from rich.markup import escape

    from loopgap.batch.job import write_store_report
    from loopgap.pipeline.plan import MIN_MODELS
    from loopgap.report import model_metrics_rich, table1_rich
    from loopgap.report.html import STALE_HEADLINE
    from loopgap.tabular import fit_width
    cfg = loaded_config(ctx).config
    root = Path(store or cfg.store.root)
    out_dir = Path(out) if out else root / cfg.report.out_dir
    written = write_store_report(root, cfg, out_dir)
    agg, study, stale, files = written.aggregates, written.study, written.stale, written.files
    if stale:
        # One line on stderr, for a script or a cron job's mail; the banners below are for the reader.
        make_console(stderr=True).print(f"loopgap: warning: {root}: not recomputed ({'; '.join(stale)}); run `loopgap "
                                        "recompute`", soft_wrap=True, markup=False)
    console = make_console()
    if stale:
        console.print(f"[bold yellow]{escape(STALE_HEADLINE)}[/bold yellow]")
        for line in stale:
            console.print(f"  [yellow]{escape(line)}[/yellow]")
    if study is None:
        for line in agg.coverage.lines(MIN_MODELS):
            console.print(escape(line), soft_wrap=not console.is_terminal)
        view = model_metrics_rich(agg.evaluated)
    else:
        view = table1_rich(study, cfg.report)
    fit_width(console, view)
    console.print(view)
    if study is not None and agg.excluded:
        console.print(f"{len(agg.excluded)} episode(s) excluded from the correlations "
                      "(incomplete or without outcome); see the report.")
    if study is not None and agg.evaluated.n_models > agg.models.n_models:
        console.print(f"{agg.evaluated.n_models - agg.models.n_models} model(s) without outcomes have offline "
                      "metrics only (in model_metrics and the report's 'Offline metrics of every model').")
    console.print(f"report: {files.html}")
