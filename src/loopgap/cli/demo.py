"""``loopgap demo``: simulate a small study, then validate, ingest, recompute and report."""

from __future__ import annotations

import click
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from loopgap.cli._common import JOBS, loaded_config, make_console


@click.command(name="demo")
@click.option("--out", "out_dir", default="loopgap-demo", show_default=True, type=click.Path(file_okay=False),
              help="Directory for the logs, the store and the report.")
@click.option("--jobs", "-j", type=JOBS, default=0, show_default=True, help="Worker processes (0 = one per core).")
@click.pass_context
def command(ctx: click.Context, out_dir: str, jobs: int) -> None:
    """Run the whole pipeline on a small simulated study and print Table 1.

    Simulates all 16 detector profiles on 12 short routes with the built-in closed-loop simulator,
    validates every log, ingests them into OUT/store, recomputes the offline metrics and the
    correlations, and writes the report to OUT/report. Running it again reuses the unchanged logs.

    \b
    Example:
      loopgap demo
      loopgap demo --out /tmp/demo && duckdb /tmp/demo/store/catalog.duckdb
    """
    # Imported here, not at module level: `loopgap --help` should not pay for torch and matplotlib.
    from loopgap.demo import run_demo
    from loopgap.report import model_metrics_rich, table1_rich
    from loopgap.sim import DEMO_STUDY, summary_table
    from loopgap.tabular import Column, TableSpec, fit_width, to_rich
    cfg = loaded_config(ctx).config
    console = make_console()
    n_episodes = 16 * int(DEMO_STUDY["routes"])
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True, disable=not console.is_terminal) as bar:
        sim_task = bar.add_task("simulating", total=n_episodes)
        step_task = bar.add_task("", total=None, visible=False)

        def step(name: str) -> None:
            if name != "simulate":
                bar.update(sim_task, visible=False)
                bar.update(step_task, description=name, visible=True)

        result = run_demo(out_dir, cfg, jobs=jobs, step=step, on_episode=lambda _e: bar.advance(sim_task))
    summary = summary_table(result.simulation)
    rows = to_rich(TableSpec(
        name="ingested_rows", title=f"store {result.out_dir / 'store'}", caption="",
        columns=(Column("table", ("table",), align="left"), Column("rows", ("rows",), lambda n: f"{n:,}")),
        rows=tuple({"table": name, "rows": n} for name, n in result.ingest.rows.items())))
    models = model_metrics_rich(result.analysis.aggregates.models)
    table1 = table1_rich(result.analysis.result, cfg.report)
    # Logs of `make demo` in CI are not terminals; rich would then cut the wide tables at 80 columns.
    fit_width(console, summary, rows, models, table1)
    console.print(summary)
    console.print(f"validate: {len(result.validation)} logs, all valid")
    console.print(rows)
    console.print(f"ingest: {result.ingest.count('ingested')} ingested, {result.ingest.count('skipped')} unchanged; "
                  f"recompute: {result.recompute.computed} episodes, {result.recompute.correlations} correlations")
    console.print(models)
    console.print(table1)
    times = ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items())
    console.print(f"timings: {times}")
    console.print(f"report: {result.report.html}")
