"""``loopgap config show``: the effective configuration and where each value came from."""

from __future__ import annotations

import json

import click

from loopgap.cli._common import loaded_config, make_console
from loopgap.config import LoadedConfig, iter_effective
from loopgap.tabular import Column, TableSpec, fit_width, to_rich


def config_spec(loaded: LoadedConfig) -> TableSpec:
    """Every effective value as a table: rows ``{key, value, source}``, the value shown as its Python repr
    (``'rule'``, ``('car',)``), so a string reads apart from a number and a tuple from a list."""
    rows = tuple({"key": key, "value": value, "source": source} for key, value, source in iter_effective(loaded))
    cols = (Column("key", ("key",), align="left"), Column("value", ("value",), repr, align="left"),
            Column("source", ("source",), align="left"))
    return TableSpec(name="config", title=f"loopgap configuration ({loaded.path or 'defaults'})", caption="",
                     columns=cols, rows=rows)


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
    if as_json:
        doc = {key: {"value": value, "source": source} for key, value, source in iter_effective(loaded)}
        click.echo(json.dumps(doc, indent=2, default=list))
        return
    console = make_console()
    view = to_rich(config_spec(loaded))
    fit_width(console, view)
    console.print(view)
