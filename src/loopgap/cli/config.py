"""``loopgap config show``: the effective configuration and where each value came from."""

from __future__ import annotations

import json

import click
from rich.console import Console
from rich.table import Table

from loopgap.cli._common import loaded_config
from loopgap.config import iter_effective


@click.group(name="config")
def command() -> None:
    """Inspect the configuration (loopgap.toml).

    \b
    Example:
      loopgap config show
      loopgap --config study.toml config show --json
    """


@command.command(name="show")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON object instead of a table.")
@click.pass_context
def show(ctx: click.Context, as_json: bool) -> None:
    """Print every effective value and its source (default, the file, or an environment variable).

    \b
    Example:
      loopgap config show
    """
    loaded = loaded_config(ctx)
    rows = iter_effective(loaded)
    if as_json:
        doc = {key: {"value": value, "source": source} for key, value, source in rows}
        click.echo(json.dumps(doc, indent=2, default=list))
        return
    table = Table(title=f"loopgap configuration ({loaded.path or 'defaults'})")
    table.add_column("key")
    table.add_column("value")
    table.add_column("source")
    for key, value, source in rows:
        table.add_row(key, repr(value), source)
    Console().print(table)
