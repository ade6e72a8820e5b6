"""Helpers shared by the subcommands: the configuration, loaded once per invocation, and the consoles."""

from __future__ import annotations

import math
from typing import Any

import click
from rich.console import Console

from loopgap.config import LoadedConfig, load_config

#: ``--jobs`` of every command: worker processes, 0 meaning one per core; a negative count is a usage error.
JOBS = click.IntRange(min=0)


class FiniteFloat(click.FloatRange):
    """A float option in a range that also refuses ``nan`` and ``inf`` (a FloatRange with only a lower
    bound lets ``--route-length inf`` through, a route that never ends)."""

    name = "finite float range"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        """The value as a float, failing on NaN, infinities and values out of range."""
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


def loaded_config(ctx: click.Context) -> LoadedConfig:
    """The configuration named by ``--config`` on the group (cached on the context)."""
    root = ctx.find_root()
    root.ensure_object(dict)
    if "loaded_config" not in root.obj:
        root.obj["loaded_config"] = load_config(root.obj.get("config_path"))
    loaded: LoadedConfig = root.obj["loaded_config"]
    return loaded


def make_console(*, stderr: bool = False) -> Console:
    """The console a command prints through. Piped or redirected, it does not fold long lines at 80 columns
    (rich's width for a non-terminal), so a message stays one line for ``grep`` and logs; tables are laid out
    at their own width by :func:`loopgap.tabular.fit_width`."""
    out = Console(stderr=stderr, highlight=False)
    if not out.is_terminal:
        out.soft_wrap = True
    return out
