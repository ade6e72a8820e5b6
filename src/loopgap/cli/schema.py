"""``loopgap schema``: the store's tables, from ``loopgap.store.schemas``."""

from __future__ import annotations

import click

from loopgap.cli._common import make_console
from loopgap.store.schemas import SCHEMA_VERSION, TABLES, describe, spec, tables_markdown
from loopgap.tabular import Column, TableSpec, fit_width, to_rich

_COLUMNS = tuple(Column(label, (key,), align="left") for label, key in (
    ("column", "column"), ("type", "type"), ("unit", "unit"), ("frame", "frame"), ("nullable", "nullable"),
    ("description", "doc")))


def schema_spec(name: str) -> TableSpec:
    """One store table's columns (rows: :func:`loopgap.store.schemas.describe`), titled with its kind, the
    schema version and what one row is."""
    s = spec(name)
    return TableSpec(name=f"schema_{name}", title=f"{name} ({s.kind}, schema v{SCHEMA_VERSION}): {s.doc}",
                     caption="", columns=_COLUMNS, rows=tuple(describe(name)))


@click.command(name="schema")
@click.argument("table", required=False)
@click.option("--markdown", is_flag=True, help="Print docs/tables.md (every table) as Markdown.")
def command(table: str | None, markdown: bool) -> None:
    """Show the columns of every store table, or of one, with type, unit, frame and meaning.

    \b
    Example:
      loopgap schema                 # every table
      loopgap schema detections      # one table
      loopgap schema --markdown > docs/tables.md
    """
    if markdown:
        click.echo(tables_markdown(), nl=False)
        return
    names = [spec(table).name] if table else list(TABLES)
    console = make_console()
    views = [to_rich(schema_spec(name)) for name in names]
    fit_width(console, *views)
    for view in views:
        console.print(view)
