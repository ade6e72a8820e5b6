"""``loopgap recompute``: the batch job (new logs, offline metrics per episode, aggregates, correlations, report)."""

from __future__ import annotations

import click
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from loopgap.cli._common import JOBS, loaded_config, make_console
from loopgap.cli._executor import executor_options, with_executor


@click.command(name="recompute")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.option("--jobs", "-j", type=JOBS, default=1, show_default=True,
              help="Worker processes for the per-episode metrics (0 = one per core).")
@click.option("--dry-run", is_flag=True, help="Print what would be recomputed and stop.")
@click.option("--force", "force", is_flag=False, flag_value="all", default=None, metavar="[STAGE]",
              help="Rerun a stage even if up to date: match, episode_metrics, aggregate, correlate or report; "
                   "alone, every stage.")
@click.option("--wait", is_flag=True, help="Wait for another loopgap process writing the store, instead of "
                                           "exiting at once.")
@executor_options
@click.pass_context
def command(ctx: click.Context, store: str | None, jobs: int, dry_run: bool, force: str | None, wait: bool,
            executor: str | None, scheduler: str | None) -> None:
    """Bring the store up to date: ingest new logs, recompute what is stale, publish the report.

    First the new and changed logs of [ingest] log_dirs are ingested (if it names any). Per
    episode: the matches of detections to ground truth under KITTI's 3D and BEV IoU and nuScenes'
    centre distance (table matches), then KITTI AP and AOS (3D and BEV IoU, R40 and R11), ID-AP,
    nuScenes AP and TP errors at 1 m, NDS (both weightings) and its ablations, ID-NDS, ADE/FDE, per
    class and distance bin (table episode_metrics). Then the per-model means over routes
    (model_metrics: every complete episode, outcome or not) and the correlations with DS,
    #collisions, RC and IS over the models with outcomes, for the class means and the classes of
    [metrics] correlated_classes (correlations; none for logs without outcomes, open-loop
    evaluation, which the summary line says). Last, each table's loose parts are packed into one
    file per model once there are enough (loopgap status shows them). Then the report is written
    to <store>/report ([report] out_dir) and published whole (readers see the old one or the new
    one). Stages whose fingerprint (inputs, code version, configuration) is unchanged are skipped;
    running it twice is safe. One writer at a time: a second run exits naming the one running,
    or waits with --wait. Each run is recorded under <store>/runs (loopgap status shows the last
    ones). See docs/operations.md for cron and systemd. With --executor dask the logs and episodes
    are converted and computed on a Dask cluster's workers, which must see the store at the same
    path (docs/scale-out.md); the store-wide stages run here.

    \b
    Example:
      loopgap recompute --store loopgap-store --jobs 2
      loopgap recompute --dry-run                  # what is stale
      loopgap recompute --force correlate          # rerun one stage (and what reads it)
      loopgap recompute --executor dask --scheduler tcp://10.0.0.5:8786
      loopgap query "select * from correlations where method = 'pearson' order by abs_r desc limit 5"
    """
    # Imported here, not at module level: `loopgap --help` should not pay for torch and matplotlib.
    from loopgap.batch.job import run_job
    from loopgap.pipeline.plan import stale_lines
    cfg = with_executor(loaded_config(ctx).config, executor, scheduler)
    root = store or cfg.store.root
    console = make_console(stderr=True)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=True, disable=not console.is_terminal) as bar:
        task = bar.add_task("recompute", total=None)
        job = run_job(root, cfg, jobs=jobs, dry_run=dry_run, force=force, wait=wait,
                      progress=lambda step, done, total: bar.update(task, description=step, completed=done,
                                                                    total=total))
    out = make_console()
    if job.pending:
        out.print(f"would ingest {job.pending} new or changed file(s) from {', '.join(cfg.ingest.log_dirs)}")
    elif job.ingest is not None:
        ing = job.ingest
        stored = ing.count("ingested") + ing.count("replaced")
        out.print(f"ingested {stored} new or changed log(s) from {', '.join(cfg.ingest.log_dirs)} "
                  f"({ing.count('skipped')} unchanged, {ing.count('quarantined')} quarantined)")
    report = job.recompute
    if report is None:
        if job.status == "stopped":
            out.print("stopped before recompute")
        return
    p = report.plan
    out.print(f"store {root}: {len(p.tasks)} episode(s) to compute, {p.up_to_date} up to date, "
              f"{len(p.removed)} removed (metric config {p.config_hash})")
    if report.dry_run:
        for t in p.tasks[:20]:
            out.print(f"  would compute {t.model} {t.route_id} ({t.episode_id[:12]}): {', '.join(t.stages)}")
        if len(p.tasks) > 20:
            out.print(f"  ... and {len(p.tasks) - 20} more")
        # The lines after the episodes' (and the removed ones') are the store-wide stages'.
        for line in stale_lines(p)[bool(p.tasks) + bool(p.removed):]:
            out.print(f"  would run {line}", soft_wrap=True)
        if not p.store_stages:
            out.print("  store-wide stages up to date")
        if report.note:
            out.print(f"[yellow]note[/yellow]: {report.note}", soft_wrap=True)
        return
    if report.upgraded:
        out.print(f"upgraded {report.upgraded} manifest entr{'y' if report.upgraded == 1 else 'ies'} to the "
                  "current store schema")
    if report.skipped and not p.store_stages:
        out.print(f"computed {report.computed} episode(s); {', '.join(report.skipped)} up to date (nothing they "
                  f"read changed since the last recompute) in {report.seconds:.1f} s")
    elif report.coverage is not None:
        cov = report.coverage
        # model_metrics holds every evaluated model; the correlations only those with outcomes (open-loop
        # episodes have none), so the two counts are said apart.
        out.print(f"computed {report.computed} episode(s); {cov.models} model(s) in model_metrics "
                  f"({cov.evaluated} episode(s)), {cov.models_correlated} with outcomes; {report.excluded} "
                  f"episode(s) excluded from correlations; {report.correlations} correlations in "
                  f"{report.seconds:.1f} s", soft_wrap=True)
    else:
        out.print(f"computed {report.computed} episode(s); {report.correlations} correlations in "
                  f"{report.seconds:.1f} s")
    if report.packed:
        out.print(f"packed {report.packed} table partition(s) (their parts merged into one file each)")
    if report.note:
        out.print(f"[yellow]note[/yellow]: {report.note}", soft_wrap=True)
    if job.report_dir is not None:
        out.print(f"report: {job.report_dir / 'report.html'}", soft_wrap=True)
    if job.status == "stopped":
        out.print(f"stopped after {', '.join(job.ran) or 'nothing'}; the next run goes on from there")
