"""``loopgap status``: what is in the store and what is stale."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import click
from rich.markup import escape

from loopgap.cli._common import loaded_config, make_console
from loopgap.tabular import Column, TableSpec, fit_width, to_rich


def rows_spec(root: str | Path, rows: Mapping[str, int],
              files: Mapping[str, tuple[int, int]] | None = None) -> TableSpec:
    """Rows per store table: ``{table, rows}``, the counts right-aligned with thousands separators; with
    ``files`` (per table, its packs and loose parts) also the files a query opens, ``{files}``."""
    cols = [Column("table", ("table",), align="left"), Column("rows", ("rows",), lambda n: f"{n:,}")]
    if files is not None:
        cols.append(Column("files", ("files",), align="left"))
    return TableSpec(name="store_rows", title=f"store {root}", caption="", columns=tuple(cols),
                     rows=tuple({"table": name, "rows": n, **({"files": _files(*files.get(name, (0, 0)))}
                                                               if files is not None else {})}
                                for name, n in rows.items()))


def _files(n_packs: int, n_loose: int) -> str:
    parts = [f"{n_packs} pack{'s' * (n_packs != 1)}"] if n_packs else []
    if n_loose or not n_packs:
        parts.append(f"{n_loose} part{'s' * (n_loose != 1)}")
    return ", ".join(parts)


@click.command(name="status")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.pass_context
def command(ctx: click.Context, store: str | None) -> None:
    """Show what the store holds and which derived results are out of date.

    Rows and files per table (packs: many parts merged into one file; parts: one file each),
    ingested files by status (ok, incomplete, quarantined, with the reasons), how many
    episodes and models have offline metrics (model_metrics) and how many have outcomes (the
    correlations; none when no episode has one: open-loop evaluation), how
    many episodes `loopgap recompute` would compute for the current configuration, and which
    store-wide stages (aggregate, correlate) are stale and why (outcomes added since the last
    recompute, a configuration change, recomputed episodes). If the store was moved or copied, it
    also rebuilds catalog.duckdb for the new place (its views refuse to read until then).

    \b
    Example:
      loopgap status --store loopgap-store
      loopgap status && loopgap recompute      # bring everything up to date
    """
    from loopgap.pipeline.plan import stale_lines
    from loopgap.pipeline.runner import MIN_MODELS, store_status
    from loopgap.store.catalog import ensure_catalog

    cfg = loaded_config(ctx).config
    st = store_status(store or cfg.store.root, cfg)
    console = make_console()
    # A moved or copied store's catalog still names the old place (its views refuse to read); status is
    # the command its error message names, so it rebuilds it here.
    if ensure_catalog(st.root):
        console.print(f"rebuilt {escape(str(Path(st.root) / 'catalog.duckdb'))} for the store's new place")
    view = to_rich(rows_spec(st.root, st.rows, st.files or None))
    fit_width(console, view)
    console.print(view)
    files = ", ".join(f"{n} {status}" for status, n in sorted(st.files_by_status.items())) or "none"
    console.print(f"ingested files: {files}")
    for path, error in st.quarantined[:10]:
        # Escaped: a reason quoting the file ("expected [0, 1]") would otherwise be read as markup and vanish.
        console.print(f"  [red]quarantined[/red] {escape(path)}: {escape(error)}", soft_wrap=True)
    if st.upgrade:
        console.print(f"[yellow]upgrade[/yellow]: {escape(st.upgrade)}", soft_wrap=not console.is_terminal)
    if st.plan is None:
        console.print("no episodes yet: run `loopgap ingest`")
        return
    if st.coverage is not None:
        # Why there are no correlations (no outcomes: open-loop evaluation), or what they leave out.
        for line in st.coverage.lines(MIN_MODELS):
            console.print(line, soft_wrap=not console.is_terminal)
    lines = stale_lines(st.plan)
    if lines:
        # Piped: one line each, for grep.
        console.print(f"[yellow]stale[/yellow]: {len(st.plan.tasks)} episode(s) to compute, {st.plan.up_to_date} "
                      f"up to date (metric config {st.plan.config_hash}); run `loopgap recompute`",
                      soft_wrap=not console.is_terminal)
        for line in lines:
            console.print(f"  {escape(line)}", soft_wrap=not console.is_terminal)
    else:
        console.print(f"up to date: {st.plan.up_to_date} episode(s) and the store-wide stages (metric config "
                      f"{st.plan.config_hash})")
