"""``loopgap schema``: the store's tables, from ``loopgap.store.schemas``."""

from __future__ import annotations

import click
from rich.console import Console
from rich.table import Table

from loopgap.store.schemas import SCHEMA_VERSION, TABLES, describe, spec, tables_markdown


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
    console = Console()
    for name in names:
        s = spec(name)
        view = Table("column", "type", "unit", "frame", "nullable", "description",
                     title=f"{name} ({s.kind}, schema v{SCHEMA_VERSION}): {s.doc}", title_justify="left")
        for row in describe(name):
            view.add_row(row["column"], row["type"], row["unit"], row["frame"], row["nullable"], row["doc"])
        console.print(view)
