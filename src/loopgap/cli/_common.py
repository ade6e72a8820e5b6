"""Helpers shared by the subcommands: loading the configuration once per invocation."""

from __future__ import annotations

import click

from loopgap.config import LoadedConfig, load_config


def loaded_config(ctx: click.Context) -> LoadedConfig:
    """The configuration named by ``--config`` on the group (cached on the context)."""
    root = ctx.find_root()
    root.ensure_object(dict)
    if "loaded_config" not in root.obj:
        root.obj["loaded_config"] = load_config(root.obj.get("config_path"))
    loaded: LoadedConfig = root.obj["loaded_config"]
    return loaded
