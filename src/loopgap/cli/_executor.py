"""``--executor`` and ``--scheduler``, shared by ``loopgap ingest`` and ``loopgap recompute`` (docs/scale-out.md)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

import click

from loopgap.config import EXECUTOR_KINDS, AppConfig, check_scheduler

F = TypeVar("F", bound=Callable[..., Any])


class SchedulerAddress(click.ParamType):
    """A Dask scheduler address (``tcp://HOST:PORT``); anything else is a usage error naming the option."""

    name = "tcp://HOST:PORT"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        """The address, checked by :func:`loopgap.config.check_scheduler`."""
        try:
            return check_scheduler(str(value))
        except ValueError as exc:
            self.fail(str(exc).removeprefix("scheduler must be "), param, ctx)


def executor_options(fn: F) -> F:
    """Add ``--executor`` and ``--scheduler`` (both default to ``[executor]``)."""
    fn = click.option("--scheduler", type=SchedulerAddress(), default=None,
                      help="Dask scheduler address (default: executor.scheduler, $LOOPGAP_DASK_SCHEDULER).")(fn)
    return click.option("--executor", "executor", type=click.Choice(EXECUTOR_KINDS), default=None,
                        help="Where logs are converted and episodes computed: local worker processes (--jobs) or "
                             "a Dask cluster (--scheduler; default: executor.kind).")(fn)


def with_executor(cfg: AppConfig, kind: str | None, scheduler: str | None) -> AppConfig:
    """``cfg`` with what ``--executor`` and ``--scheduler`` say (None: as configured).

    Raises:
        click.UsageError: ``--scheduler`` while the executor is local (it would be ignored).
    """
    kind = kind or cfg.executor.kind
    if scheduler is not None and kind != "dask":
        raise click.UsageError("--scheduler is only for --executor dask (the executor is 'local')")
    executor = dataclasses.replace(cfg.executor, kind=kind, scheduler=scheduler or cfg.executor.scheduler)
    return dataclasses.replace(cfg, executor=executor)
