"""Helpers shared by the subcommands: the configuration, loaded once per invocation, and the consoles."""

from __future__ import annotations

import click
from rich.console import Console

from loopgap.config import LoadedConfig, load_config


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
