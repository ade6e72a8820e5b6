"""``loopgap query``: SQL over the store's tables."""

from __future__ import annotations

import sys

import click
from rich.console import Console
from rich.table import Table

from loopgap.cli._common import loaded_config
from loopgap.queries import FORMATS, render, run_query, write_result


@click.command(name="query")
@click.argument("sql")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="table", show_default=True,
              help="Output format.")
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Write the result to this file instead of stdout (required for parquet on a terminal).")
@click.option("--max-rows", default=50, show_default=True, help="Rows shown by --format table.")
@click.option("--timeout", "timeout_s", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Interrupt the query after this many seconds (default: query.timeout_s, 60).")
@click.pass_context
def command(ctx: click.Context, sql: str, store: str | None, fmt: str, out: str | None, max_rows: int,
            timeout_s: float | None) -> None:
    """Run one read-only SQL statement over the store's tables (DuckDB, sandboxed: docs/security.md).

    Every table of `loopgap schema` is a view: episodes, frames, ground_truth, detections, tracks,
    waypoints, events, outcomes, the derived tables, and manifest.

    \b
    Example:
      loopgap query "select model, count(*) as n from detections group by model"
      loopgap query "from outcomes" --format csv --out outcomes.csv
      loopgap query "from frames" --format parquet --out frames.parquet
    """
    config = loaded_config(ctx).config
    table = run_query(store or config.store.root, sql, config.query, timeout_s)
    if fmt == "table" and out is None:
        console = Console()
        view = Table(*table.schema.names, show_lines=False)
        for row in table.slice(0, max_rows).to_pylist():
            view.add_row(*("" if v is None else str(v) for v in row.values()))
        console.print(view)
        more = table.num_rows - min(max_rows, table.num_rows)
        console.print(f"{table.num_rows} rows" + (f" ({more} not shown; use --format csv)" if more else ""))
        return
    data = render(table, "csv" if fmt == "table" else fmt)
    if out is not None:
        write_result(data, out)
        click.echo(f"{table.num_rows} rows written to {out}", err=True)
    else:
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
