"""``loopgap recompute``: offline metrics per episode, per-model aggregates, correlations."""

from __future__ import annotations

import click
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from loopgap.cli._common import JOBS, loaded_config, make_console


@click.command(name="recompute")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.option("--jobs", "-j", type=JOBS, default=1, show_default=True,
              help="Worker processes for the per-episode metrics (0 = one per core).")
@click.option("--dry-run", is_flag=True, help="Print what would be recomputed and stop.")
@click.option("--force", is_flag=True, help="Recompute every episode, even if up to date.")
@click.pass_context
def command(ctx: click.Context, store: str | None, jobs: int, dry_run: bool, force: bool) -> None:
    """Recompute the offline metrics of every ingested episode, then aggregate and correlate.

    Per episode: the matches of detections to ground truth under KITTI's 3D and BEV IoU and nuScenes'
    centre distance (table matches), then KITTI AP and AOS (3D and BEV IoU, R40 and R11), ID-AP,
    nuScenes AP and TP errors at 1 m, NDS (both weightings) and its ablations, ID-NDS, ADE/FDE, per
    class and distance bin (table episode_metrics). Then the per-model means over routes
    (model_metrics: every complete episode, outcome or not) and the correlations with DS,
    #collisions, RC and IS over the models with outcomes, for the class means and the classes of
    [metrics] correlated_classes (correlations; none for logs without outcomes, open-loop
    evaluation, which the summary line says). Last, each table's loose parts are packed into one
    file per model once there are enough (loopgap status shows them). Stages whose fingerprint
    (inputs, code version, configuration) is unchanged are skipped; running it twice is safe.

    \b
    Example:
      loopgap recompute --store loopgap-store --jobs 2
      loopgap recompute --dry-run                  # what is stale
      loopgap query "select * from correlations where method = 'pearson' order by abs_r desc limit 5"
    """
    # Imported here, not at module level: `loopgap --help` should not pay for torch and matplotlib.
    from loopgap.pipeline.plan import stale_lines
    from loopgap.pipeline.runner import recompute
    cfg = loaded_config(ctx).config
    root = store or cfg.store.root
    console = make_console(stderr=True)
    with Progress(TextColumn("recompute"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=True, disable=not console.is_terminal) as bar:
        task = bar.add_task("episodes", total=None)
        report = recompute(root, cfg, jobs=jobs, dry_run=dry_run, force=force,
                           progress=lambda done, total: bar.update(task, completed=done, total=total))
    out = make_console()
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
