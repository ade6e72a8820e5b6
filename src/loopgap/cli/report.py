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
    configuration change), it says so on stderr and in a banner atop the report. Writes Table 1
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

    from loopgap.pipeline.plan import stale_lines
    from loopgap.pipeline.runner import build_study, current_plan
    from loopgap.report import render_report, table1_rich
    from loopgap.report.html import STALE_HEADLINE
    from loopgap.tabular import fit_width
    cfg = loaded_config(ctx).config
    root = Path(store or cfg.store.root)
    analysis = build_study(root, cfg)
    plan = current_plan(root, cfg)
    stale = stale_lines(plan) if plan is not None else []
    if stale:
        # One line on stderr, for a script or a cron job's mail; the banners below are for the reader.
        make_console(stderr=True).print(f"loopgap: warning: {root}: not recomputed ({'; '.join(stale)}); run `loopgap "
                                        "recompute`", soft_wrap=True, markup=False)
    out_dir = Path(out) if out else root / cfg.report.out_dir
    files = render_report(analysis.aggregates.models, analysis.result, out_dir, cfg.report,
                          excluded=analysis.aggregates.excluded, correlate_cfg=cfg.correlate, stale=stale)
    console = make_console()
    if stale:
        console.print(f"[bold yellow]{escape(STALE_HEADLINE)}[/bold yellow]")
        for line in stale:
            console.print(f"  [yellow]{escape(line)}[/yellow]")
    view = table1_rich(analysis.result, cfg.report)
    fit_width(console, view)
    console.print(view)
    if analysis.aggregates.excluded:
        console.print(f"{len(analysis.aggregates.excluded)} episode(s) excluded from the correlations "
                      "(incomplete or without outcome); see the report.")
    console.print(f"report: {files.html}")
