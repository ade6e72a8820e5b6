"""``loopgap query``: SQL over the store's tables, ad hoc or by name (``--name``, ``--list``)."""

from __future__ import annotations

import sys

import click
import pyarrow as pa
from rich.text import Text

from loopgap.cli._common import loaded_config, make_console
from loopgap.errors import LoopgapError
from loopgap.queries import FORMATS, Param, catalog, render, run_named, run_query, write_result
from loopgap.tabular import Column, TableSpec, fit_width, plain, to_rich

#: Rows ``--format table`` shows unless ``--max-rows`` says otherwise.
DEFAULT_MAX_ROWS = 50


class QueryUsageError(LoopgapError):
    """A command line that does not make sense (exit 2, one line, like click's usage errors but without the
    usage text, so that a script's log shows the reason on the line it failed)."""

    exit_code = 2

    def __init__(self, problem: str) -> None:
        self.problem = problem
        super().__init__(f"query: {problem}")


def _is_number(t: pa.DataType) -> bool:
    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_decimal(t)


def _rows(n: int) -> str:
    return f"{n:,} row" + ("" if n == 1 else "s")


def _stdout_is_terminal() -> bool:
    return sys.stdout.isatty()


def result_spec(table: pa.Table, max_rows: int | None) -> TableSpec:
    """The first ``max_rows`` rows (all if None) of a query result as a table: numbers right-aligned, NULL as
    an empty cell.

    Rows are keyed by column position, since SQL allows two result columns of the same name
    (``select 1 as a, 2 as a``).
    """
    head = table if max_rows is None else table.slice(0, max_rows)
    keys = [f"c{j}" for j in range(head.num_columns)]
    cols = tuple(Column(name, (key,), plain, align="right" if _is_number(f.type) else "left")
                 for name, key, f in zip(table.schema.names, keys, table.schema, strict=True))
    rows = tuple(dict(zip(keys, values, strict=True))
                 for values in zip(*(c.to_pylist() for c in head.columns), strict=True))
    return TableSpec(name="query", title="", caption="", columns=cols, rows=rows)


def list_table() -> pa.Table:
    """The named queries as a table: name, parameters (``name TYPE = default``, ``; ``-separated), description."""
    queries = list(catalog().values())
    return pa.table({
        "name": [q.name for q in queries],
        "parameters": ["; ".join(p.signature for p in q.params) for q in queries],
        "description": [q.description for q in queries],
    })


def list_text() -> list[str]:
    """The named queries for a reader: per query its name, its description indented, then one line per
    parameter (``-p name=TYPE``, default, what it means), and a blank line.

    Lines, not a table: a description is a sentence or two, which a table column would either cut or fold
    into a column of words; piped, each line stays whole for ``grep``.
    """
    lines: list[str] = []
    for q in catalog().values():
        lines += [q.name, f"  {q.description}"]
        usage = [f"-p {p.name}={p.type}" for p in q.params]
        defaults = ["required" if p.required else f"default {Param.show(p.default)}" for p in q.params]
        wu, wd = (max((len(x) for x in col), default=0) for col in (usage, defaults))
        for u, d, p in zip(usage, defaults, q.params, strict=True):
            choices = f" (one of {', '.join(Param.show(c) for c in p.choices)})" if p.choices else ""
            lines.append(f"    {u:<{wu}}  {d:<{wd}}  {p.doc}{choices}")
        lines.append("")
    return lines


def _params(pairs: tuple[str, ...]) -> dict[str, str]:
    """``-p key=value`` options as a dict (values stay text: the query's header gives their types)."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise QueryUsageError(f"-p {pair!r}: expected KEY=VALUE")
        if key in out:
            raise QueryUsageError(f"-p {key}: given twice")
        out[key] = value
    return out


def _check_usage(sql: str | None, name: str | None, list_: bool, params: tuple[str, ...], fmt: str,
                 out: str | None, max_rows: int | None) -> None:
    """One line for each command line that cannot run (exit 2), before the store is opened."""
    given = [what for what, on in (("SQL", sql is not None), ("--name", name is not None), ("--list", list_)) if on]
    if len(given) != 1:
        raise QueryUsageError("give one of SQL, --name NAME or --list" if not given
                              else f"give one of SQL, --name NAME or --list, not {' and '.join(given)}")
    if params and name is None:
        raise QueryUsageError("-p sets a parameter of a named query: use it with --name NAME")
    if max_rows is not None and max_rows < 1:
        raise QueryUsageError(f"--max-rows must be at least 1, got {max_rows} (--format csv shows every row)")
    if fmt == "parquet" and out is None and _stdout_is_terminal():
        raise QueryUsageError("--format parquet writes binary data: give --out FILE or redirect stdout")


@click.command(name="query")
@click.argument("sql", required=False)
@click.option("--name", "name", default=None, metavar="NAME", help="Run a named query (see --list).")
@click.option("-p", "--param", "params", multiple=True, metavar="KEY=VALUE",
              help="A parameter of the named query (repeatable); the value is parsed as the declared type.")
@click.option("--list", "list_", is_flag=True, help="List the named queries: name, parameters, description.")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="table", show_default=True,
              help="Output format.")
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Write the result to this file instead of stdout (required for parquet on a terminal).")
@click.option("--max-rows", type=int, default=None,
              help=f"Rows shown by --format table (default {DEFAULT_MAX_ROWS}); other formats write every row.")
@click.option("--timeout", "timeout_s", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Interrupt the query after this many seconds (default: query.timeout_s, 60).")
@click.pass_context
def command(ctx: click.Context, sql: str | None, name: str | None, params: tuple[str, ...], list_: bool,
            store: str | None, fmt: str, out: str | None, max_rows: int | None, timeout_s: float | None) -> None:
    """Run one read-only SQL statement over the store's tables (DuckDB, sandboxed: docs/security.md), or a
    named query (docs/queries.md).

    Every table of `loopgap schema` is a view: episodes, frames, ground_truth, detections, tracks,
    waypoints, events, outcomes, the derived tables, and manifest; `outcome` gives the one outcome that
    counts per episode.

    \b
    Example:
      loopgap query "select model, count(*) as n from detections group by model"
      loopgap query "from outcome" --format csv --out outcome.csv
      loopgap query --list
      loopgap query --name worst_routes -p n=3 -p model=pointpillars@80h
    """
    _check_usage(sql, name, list_, params, fmt, out, max_rows)
    values = _params(params)
    if list_ and fmt == "table" and out is None:
        console = make_console()
        for line in list_text():
            console.print(Text(line))
        console.print(f"{len(catalog())} named queries: loopgap query --name NAME [-p KEY=VALUE ...] (docs/queries.md)")
        return
    if list_:
        table, limit = list_table(), None
    else:
        config = loaded_config(ctx).config
        root = store or config.store.root
        if name is not None:
            table = run_named(root, name, values, config.query, timeout_s)
        else:
            assert sql is not None  # _check_usage: exactly one of sql, name, list_
            table = run_query(root, sql, config.query, timeout_s)
        limit = max_rows or DEFAULT_MAX_ROWS
    if fmt == "table" and out is None:
        console = make_console()
        view = to_rich(result_spec(table, limit))
        fit_width(console, view)
        console.print(view)
        more = table.num_rows - (table.num_rows if limit is None else min(limit, table.num_rows))
        console.print(_rows(table.num_rows) + (f" ({more} not shown; use --max-rows or --format csv)" if more else ""))
        return
    data = render(table, "csv" if fmt == "table" else fmt)
    if out is not None:
        write_result(data, out)
        click.echo(f"{_rows(table.num_rows)} written to {out}", err=True)
    else:
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
