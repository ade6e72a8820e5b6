"""``loopgap status``: what is in the store and what is stale."""

from __future__ import annotations

import click
from rich.console import Console
from rich.table import Table

from loopgap.cli._common import loaded_config


@click.command(name="status")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.pass_context
def command(ctx: click.Context, store: str | None) -> None:
    """Show what the store holds and which derived results are out of date.

    Rows per table, ingested files by status (ok, incomplete, quarantined, with the reasons), and how
    many episodes `loopgap recompute` would compute for the current configuration.

    \b
    Example:
      loopgap status --store loopgap-store
      loopgap status && loopgap recompute      # bring everything up to date
    """
    from loopgap.pipeline.runner import store_status

    cfg = loaded_config(ctx).config
    st = store_status(store or cfg.store.root, cfg)
    console = Console(highlight=False)
    rows = Table("table", "rows", title=f"store {st.root}", title_justify="left")
    for name, n in st.rows.items():
        rows.add_row(name, f"{n:,}")
    console.print(rows)
    files = ", ".join(f"{n} {status}" for status, n in sorted(st.files_by_status.items())) or "none"
    console.print(f"ingested files: {files}")
    for path, error in st.quarantined[:10]:
        console.print(f"  [red]quarantined[/red] {path}: {error}", soft_wrap=True)
    if st.plan is None:
        console.print("no episodes yet: run `loopgap ingest`")
    elif st.plan.tasks or not st.has_correlations:
        console.print(f"[yellow]stale[/yellow]: {len(st.plan.tasks)} episode(s) to compute, {st.plan.up_to_date} "
                      f"up to date (metric config {st.plan.config_hash}); run `loopgap recompute`")
        per_stage: dict[str, int] = {}
        for t in st.plan.tasks:
            for name in t.stages:
                per_stage[name] = per_stage.get(name, 0) + 1
        if per_stage:
            console.print("  by stage: " + ", ".join(f"{name} {n}" for name, n in per_stage.items()))
    else:
        console.print(f"up to date: {st.plan.up_to_date} episode(s) (metric config {st.plan.config_hash})")
