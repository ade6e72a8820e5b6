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

    Needs `loopgap recompute` first. Writes Table 1 (metric, |r| with DS, |r| with #collisions) in
    Markdown, CSV, JSON and HTML with bootstrap CIs, the NDS ablation and inverse-distance tables,
    the figures (PNG and SVG) and report.html, a self-contained page with a findings paragraph.

    \b
    Example:
      loopgap report --store loopgap-store --out report/
      xdg-open report/report.html
    """
    # Imported here, not at module level: `loopgap --help` should not pay for torch and matplotlib.
    from loopgap.pipeline.runner import build_study
    from loopgap.report import render_report, table1_rich
    from loopgap.tabular import fit_width
    cfg = loaded_config(ctx).config
    root = Path(store or cfg.store.root)
    analysis = build_study(root, cfg)
    out_dir = Path(out) if out else root / cfg.report.out_dir
    files = render_report(analysis.aggregates.models, analysis.result, out_dir, cfg.report,
                          excluded=analysis.aggregates.excluded, correlate_cfg=cfg.correlate)
    console = make_console()
    view = table1_rich(analysis.result, cfg.report)
    fit_width(console, view)
    console.print(view)
    if analysis.aggregates.excluded:
        console.print(f"{len(analysis.aggregates.excluded)} episode(s) excluded from the correlations "
                      "(incomplete or without outcome); see the report.")
    console.print(f"report: {files.html}")
