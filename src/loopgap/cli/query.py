"""``loopgap query``: SQL over the store's tables."""

from __future__ import annotations

import sys

import click
import pyarrow as pa

from loopgap.cli._common import loaded_config, make_console
from loopgap.queries import FORMATS, render, run_query, write_result
from loopgap.tabular import Column, TableSpec, fit_width, plain, to_rich


def _is_number(t: pa.DataType) -> bool:
    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_decimal(t)


def _rows(n: int) -> str:
    return f"{n:,} row" + ("" if n == 1 else "s")


def result_spec(table: pa.Table, max_rows: int) -> TableSpec:
    """The first ``max_rows`` rows of a query result as a table: numbers right-aligned, NULL as an empty cell.

    Rows are keyed by column position, since SQL allows two result columns of the same name
    (``select 1 as a, 2 as a``).
    """
    head = table.slice(0, max_rows)
    keys = [f"c{j}" for j in range(head.num_columns)]
    cols = tuple(Column(name, (key,), plain, align="right" if _is_number(f.type) else "left")
                 for name, key, f in zip(table.schema.names, keys, table.schema, strict=True))
    rows = tuple(dict(zip(keys, values, strict=True))
                 for values in zip(*(c.to_pylist() for c in head.columns), strict=True))
    return TableSpec(name="query", title="", caption="", columns=cols, rows=rows)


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
        console = make_console()
        view = to_rich(result_spec(table, max_rows))
        fit_width(console, view)
        console.print(view)
        more = table.num_rows - min(max_rows, table.num_rows)
        console.print(_rows(table.num_rows) + (f" ({more} not shown; use --format csv)" if more else ""))
        return
    data = render(table, "csv" if fmt == "table" else fmt)
    if out is not None:
        write_result(data, out)
        click.echo(f"{_rows(table.num_rows)} written to {out}", err=True)
    else:
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
