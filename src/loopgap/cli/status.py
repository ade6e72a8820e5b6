"""``loopgap status``: what is in the store and what is stale."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich.markup import escape

from loopgap.cli._common import loaded_config, make_console
from loopgap.tabular import Column, TableSpec, fit_width, to_rich

if TYPE_CHECKING:
    from rich.console import Console

    from loopgap.pipeline.coverage import Coverage
    from loopgap.pipeline.plan import Plan
    from loopgap.store.runs import RunRecord

#: The most characters of a failed run's error the runs table shows (the record has it whole).
ERROR_CHARS = 60


def rows_spec(root: str | Path, rows: Mapping[str, int],
              files: Mapping[str, tuple[int, int]] | None = None) -> TableSpec:
    """Rows per store table: ``{table, rows}``, the counts right-aligned with thousands separators; with
    ``files`` (per table, its packs and loose parts) also the files a query opens, ``{files}``."""
    cols = [Column("table", ("table",), align="left"), Column("rows", ("rows",), lambda n: f"{n:,}")]
    if files is not None:
        cols.append(Column("files", ("files",), align="left"))
    return TableSpec(name="store_rows", title=f"store {root}", caption="", columns=tuple(cols),
                     rows=tuple({"table": name, "rows": n, **({"files": _files(*files.get(name, (0, 0)))}
                                                               if files is not None else {})}
                                for name, n in rows.items()))


def _files(n_packs: int, n_loose: int) -> str:
    parts = [f"{n_packs} pack{'s' * (n_packs != 1)}"] if n_packs else []
    if n_loose or not n_packs:
        parts.append(f"{n_loose} part{'s' * (n_loose != 1)}")
    return ", ".join(parts)


def runs_spec(runs: Sequence[RunRecord]) -> TableSpec:
    """The last runs of the batch job, newest first: ``{started, seconds, trigger, status, ran, error}``,
    started to the second in UTC, the duration as ``0.8 s``, ``12 s``, ``3m 05s`` or ``2h 01m``, the stages
    in the order they ran and the error cut to :data:`ERROR_CHARS` characters (no error column when no run
    failed)."""
    cols = [Column("started (UTC)", ("started",), _started, align="left"), Column("took", ("seconds",), _took),
            Column("trigger", ("trigger",), align="left"), Column("status", ("status",), align="left"),
            Column("ran", ("ran",), align="left")]
    if any(r.error for r in runs):  # an empty column is only width
        cols.append(Column("error", ("error",), _trim, align="left"))
    return TableSpec(name="store_runs", title="last run" if len(runs) == 1 else f"last {len(runs)} runs",
                     caption="", columns=tuple(cols),
                     rows=tuple({"started": r.started_at, "seconds": r.seconds, "trigger": r.trigger,
                                 "status": r.status, "ran": ", ".join(r.ran) or "nothing (up to date)",
                                 "error": r.error} for r in runs))


def _started(stamp: str) -> str:
    try:
        t = datetime.fromisoformat(stamp)
    except ValueError:
        return stamp
    t = t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)
    return t.strftime("%Y-%m-%d %H:%M:%S")


def _took(seconds: float | None) -> str:
    if seconds is None or seconds < 0:
        return "?"
    if seconds < 10:
        # Times recorded to the second give whole seconds: no tenth they do not have.
        return f"{seconds:.0f} s" if float(seconds).is_integer() else f"{seconds:.1f} s"
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60}m {s % 60:02d}s"
    return f"{s // 3600}h {s % 3600 // 60:02d}m"


def _trim(error: str | None) -> str:
    if not error:
        return ""
    line = " ".join(error.split())  # one line, whatever the record holds
    return line if len(line) <= ERROR_CHARS else line[: ERROR_CHARS - 3] + "..."


@click.command(name="status")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.pass_context
def command(ctx: click.Context, store: str | None) -> None:
    """Show what the store holds and which derived results are out of date.

    Rows and files per table (packs: many parts merged into one file; parts: one file each),
    ingested files by status (ok, incomplete, quarantined, with the reasons), how many
    episodes and models have offline metrics (model_metrics) and how many have outcomes (the
    correlations; none when no episode has one: open-loop evaluation), how
    many episodes `loopgap recompute` would compute for the current configuration, and which
    store-wide stages (aggregate, correlate) are stale and why (outcomes added since the last
    recompute, a configuration change, recomputed episodes), and the last five runs of the batch job
    (`loopgap recompute`, `loopgap schedule`; from <store>/runs). If the store was moved or copied, it
    also rebuilds catalog.duckdb for the new place (its views refuse to read until then).

    \b
    Example:
      loopgap status --store loopgap-store
      loopgap status && loopgap recompute      # bring everything up to date
    """
    from loopgap.batch.job import report_line
    from loopgap.pipeline.plan import MIN_MODELS
    from loopgap.pipeline.status import store_status
    from loopgap.store.catalog import ensure_catalog

    cfg = loaded_config(ctx).config
    st = store_status(store or cfg.store.root, cfg)
    console = make_console()
    # A moved or copied store's catalog still names the old place (its views refuse to read); status is
    # the command its error message names, so it rebuilds it here.
    if ensure_catalog(st.root):
        console.print(f"rebuilt {escape(str(Path(st.root) / 'catalog.duckdb'))} for the store's new place")
    view = to_rich(rows_spec(st.root, st.rows, st.files or None))
    fit_width(console, view)
    console.print(view)
    files = ", ".join(f"{n} {status}" for status, n in sorted(st.files_by_status.items())) or "none"
    console.print(f"ingested files: {files}")
    for path, error in st.quarantined[:10]:
        # Escaped: a reason quoting the file ("expected [0, 1]") would otherwise be read as markup and vanish.
        console.print(f"  [red]quarantined[/red] {escape(path)}: {escape(error)}", soft_wrap=True)
    if st.upgrade:
        console.print(f"[yellow]upgrade[/yellow]: {escape(st.upgrade)}", soft_wrap=not console.is_terminal)
    if st.plan is None:
        console.print("no episodes yet: run `loopgap ingest`")
    else:
        _print_plan(console, st.plan, st.coverage, MIN_MODELS)
        console.print(escape(report_line(st.root, cfg)), soft_wrap=True)
    if st.runs:
        runs = to_rich(runs_spec(st.runs))
        fit_width(console, runs)
        console.print(runs)
    else:
        console.print("runs: none recorded yet")


def _print_plan(console: Console, plan: Plan, coverage: Coverage | None, min_models: int) -> None:
    """What the coverage and the recompute plan say (a store with episodes)."""
    from loopgap.pipeline.plan import stale_lines

    if coverage is not None:
        # Why there are no correlations (no outcomes: open-loop evaluation), or what they leave out.
        for line in coverage.lines(min_models):
            console.print(line, soft_wrap=not console.is_terminal)
    lines = stale_lines(plan)
    if lines:
        # Piped: one line each, for grep.
        console.print(f"[yellow]stale[/yellow]: {len(plan.tasks)} episode(s) to compute, {plan.up_to_date} "
                      f"up to date (metric config {plan.config_hash}); run `loopgap recompute`",
                      soft_wrap=not console.is_terminal)
        for line in lines:
            console.print(f"  {escape(line)}", soft_wrap=not console.is_terminal)
    else:
        console.print(f"up to date: {plan.up_to_date} episode(s) and the store-wide stages (metric config "
                      f"{plan.config_hash})")
