"""``loopgap ingest``: episode logs and leaderboard results into the Parquet store."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from loopgap.cli._common import JOBS, loaded_config, make_console
from loopgap.cli._executor import executor_options, with_executor
from loopgap.errors import IngestError
from loopgap.tabular import Column, TableSpec, fit_width, to_rich

if TYPE_CHECKING:  # the command imports ingest when it runs: `loopgap --help` should not pay for it
    from loopgap.ingest import FileOutcome, IngestReport


def files_spec(report: IngestReport) -> TableSpec:
    """The run's files by what happened to them: rows ``{files, n}``, titled with the store."""
    counts = (("ingested", report.count("ingested") + report.count("replaced")),
              ("  of which replaced", report.count("replaced")),
              ("skipped (unchanged)", report.count("skipped")),
              ("duplicate (copy in this run)", report.count("duplicate")),
              ("vanished (removed while running)", report.count("vanished")),
              ("incomplete", report.incomplete), ("quarantined", report.quarantined),
              ("ignored", report.count("ignored")))
    return TableSpec(name="ingest_files", title=f"store {report.root}", caption="",
                     columns=(Column("files", ("files",), align="left"), Column("n", ("n",))),
                     rows=tuple({"files": label, "n": n} for label, n in counts))


def rows_written_spec(report: IngestReport) -> TableSpec:
    """Rows written per table in this run: ``{table, rows}``, counts with thousands separators."""
    return TableSpec(name="ingest_rows", title="", caption="",
                     columns=(Column("table", ("table",), align="left"),
                              Column("rows written", ("rows",), lambda n: f"{n:,}")),
                     rows=tuple({"table": name, "rows": n} for name, n in report.rows.items()))


@click.command(name="ingest")
# A named path that does not exist is a usage error (exit 2) before the store is touched; one that vanishes
# while the run goes on is the run's to report.
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.option("--jobs", "-j", type=JOBS, default=None,
              help="Worker processes (default: ingest.jobs; 0 = one per core).")
@click.option("--replace", is_flag=True,
              help="Replace a stored episode whose (model, route, repetition) arrives with different content.")
@click.option("--model", default=None,
              help="Model of CARLA leaderboard results files (default: the file's directory name).")
@click.option("--wait", is_flag=True, help="Wait for another loopgap process writing the store, instead of "
                                           "exiting at once.")
@executor_options
@click.pass_context
def command(ctx: click.Context, paths: tuple[str, ...], store: str | None, jobs: int | None, replace: bool,
            model: str | None, wait: bool, executor: str | None, scheduler: str | None) -> None:
    """Ingest MCAP episode logs (and CARLA leaderboard results JSON) into the Parquet store.

    PATHS are files or directories, searched recursively for *.mcap and *.json. Files already in the
    store (same content hash) are skipped, and so are copies of a file given in the same run (each named
    as a duplicate of the first). A bad file gets one line saying what is wrong and is quarantined; the
    batch goes on. Exits 3 when any file was quarantined or vanished during the run, or a directory could
    not be read. With --executor dask the files are converted on a Dask cluster's workers, which
    must see the logs and the store at the same paths (docs/scale-out.md).

    \b
    Example:
      loopgap ingest runs/ --store loopgap-store --jobs 2
      loopgap ingest results/pointpillars@36h/results.json      # leaderboard outcomes
      loopgap ingest runs/ --replace                             # re-recorded episodes win
      loopgap ingest /shared/runs --executor dask --scheduler tcp://10.0.0.5:8786
    """
    from loopgap.ingest import ingest_paths

    cfg = with_executor(loaded_config(ctx).config, executor, scheduler)
    root = store or cfg.store.root
    console = make_console(stderr=True)
    problems: list[FileOutcome] = []
    with Progress(TextColumn("ingest"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[name]}"),
                  TimeRemainingColumn(), console=console, transient=True,
                  # Piped, a bar is never drawn, yet its stop wrote a blank line to stderr.
                  disable=not console.is_terminal) as bar:
        task = bar.add_task("ingest", total=None, name="")

        def progress(done: int, total: int, outcome: FileOutcome) -> None:
            bar.update(task, completed=done, total=total, name=outcome.path.rsplit("/", 1)[-1])
            if outcome.action == "quarantined":
                bar.console.print(f"[red]quarantined[/red] {escape(outcome.error)}", markup=True, soft_wrap=True)
                problems.append(outcome)
            elif outcome.action in ("duplicate", "vanished"):
                bar.console.print(f"[yellow]{outcome.action}[/yellow] {escape(outcome.error)}", soft_wrap=True)
            elif outcome.status == "incomplete" and outcome.action != "skipped":
                bar.console.print(f"[yellow]incomplete[/yellow] {escape(outcome.path)}: {escape(outcome.error)}",
                                  soft_wrap=True)

        report = ingest_paths(list(paths), root, jobs=cfg.ingest.jobs if jobs is None else jobs, replace=replace,
                              model=model, adapter_topics=cfg.ingest.adapter_topics, limits=cfg.ingest,
                              progress=progress, wait=wait, executor=cfg.executor)
    for line in report.unreadable:
        console.print(f"[yellow]unreadable[/yellow] {escape(line)}", soft_wrap=True)
    for d in report.empty:
        console.print(f"[yellow]empty[/yellow] {escape(d)}: no *.mcap or *.json files found")
    for f in report.files:
        if f.action == "ignored":
            console.print(f"ignored {escape(f.path)}: {escape(f.notes[0])}")
        elif f.kind == "leaderboard" and f.action == "ingested":
            console.print(escape(f"leaderboard {f.path} (model {f.model}): " + "; ".join(f.notes)))
    if not report.files:
        raise IngestError(", ".join(paths), "nothing to ingest (no *.mcap or *.json files)")
    out = make_console()
    views = (to_rich(files_spec(report)), to_rich(rows_written_spec(report)))
    fit_width(out, *views)
    for view in views:
        out.print(view)
    out.print(f"{report.bytes_read / 1e6:.1f} MB read in {report.seconds:.2f} s ({report.mb_per_s:.1f} MB/s)")
    ctx.exit(report.exit_code)
