"""``loopgap schedule``: the batch job in a long-lived process, every interval or at cron times."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from loopgap.cli._common import JOBS, loaded_config


def _schedule_option(make: str) -> Callable[[click.Context, click.Parameter, str | None], Any]:
    """The callback of ``--every`` or ``--cron``: the value parsed by ``Schedule.<make>``, a bad one a usage
    error naming the option."""

    def parse(ctx: click.Context, param: click.Parameter, value: str | None) -> Any:
        from loopgap.batch.schedule import Schedule

        if value is None:
            return None
        try:
            return getattr(Schedule, make)(value)
        except ValueError as exc:
            raise click.BadParameter(str(exc), ctx, param) from None

    return parse


@click.command(name="schedule")
@click.option("--every", "every", metavar="INTERVAL", callback=_schedule_option("every"),
              help="Run now, then at this interval after the first start: 15m, 30s, 2h, 1h30m, 90 (seconds).")
@click.option("--cron", "cron", metavar="EXPR", callback=_schedule_option("from_cron"),
              help="Run at the times of this crontab expression (five fields, local time), e.g. '*/15 * * * *'.")
@click.option("--once", is_flag=True,
              help="Run the job once now and exit (for cron and systemd timers, which do the scheduling).")
@click.option("--store", "store", default=None, help="Store root (default: store.root, $LOOPGAP_STORE).")
@click.option("--jobs", "-j", type=JOBS, default=1, show_default=True,
              help="Worker processes for ingest and the per-episode metrics (0 = one per core).")
@click.option("--wait", is_flag=True, help="When another loopgap process is writing the store, wait for it "
                                           "instead of skipping this run.")
@click.pass_context
def command(ctx: click.Context, every: Any, cron: Any, once: bool, store: str | None, jobs: int,
            wait: bool) -> None:
    """Run the batch job (loopgap recompute: ingest new logs of [ingest] log_dirs, recompute
    what is stale, publish the report) on a schedule, in this process, until stopped.

    Give --every or --cron, or --once alone. Runs never overlap: a run that outlasts its slot
    makes the next run the first slot after it ends (missed slots are not queued). A run that
    fails prints its error on one line to stderr and the schedule goes on; a run that finds the
    store locked by another loopgap process is such a failure, unless --wait. SIGTERM or Ctrl-C
    stop it after the current stage (a second Ctrl-C exits at once); it then exits 0. Each run
    prints one line (start, result, time taken, next run) and is recorded under <store>/runs
    (loopgap status shows the last ones). With --once the exit code is the run's: 0, or 1 if it
    failed. Cron expressions are read in the local time zone ($TZ, else /etc/localtime), as cron
    reads them. docs/operations.md has cron and systemd recipes.

    \b
    Example:
      loopgap schedule --every 15m --store loopgap-store --jobs 2
      loopgap schedule --cron "30 2 * * *"         # every night at 02:30
      loopgap schedule --once --wait               # from a crontab line or a systemd timer
    """
    if every is not None and cron is not None:
        raise click.UsageError("give --every or --cron, not both")
    if once and (every is not None or cron is not None):
        raise click.UsageError("--once runs the job once now; it takes no --every or --cron")
    if not once and every is None and cron is None:
        raise click.UsageError("give --every INTERVAL or --cron EXPR (or --once)")
    # Imported here, not at module level: `loopgap --help` should not pay for torch and matplotlib.
    from loopgap.batch.job import JobReport, run_job
    from loopgap.batch.schedule import run_schedule

    cfg = loaded_config(ctx).config
    root = store or cfg.store.root

    def run(should_stop: Any) -> str:
        job: JobReport = run_job(root, cfg, jobs=jobs, wait=wait, trigger="schedule", should_stop=should_stop)
        rec, ing = job.record, job.ingest
        counts = [f"{rec.ingested} log(s) ingested"] if rec.ingested else []
        if ing is not None and ing.count("quarantined"):
            # Retried by every run until the file changes or goes (a log still being written among them).
            counts.append(f"{ing.count('quarantined')} quarantined (loopgap status)")
        if rec.computed:
            counts.append(f"{rec.computed} episode(s) computed")
        what = f"ran {', '.join(job.ran)}" if job.ran else "up to date"
        return f"{job.status}: {what}" + (f" ({', '.join(counts)})" if counts else "")

    code = run_schedule(every or cron, run, once=once, log=click.echo,
                        log_error=lambda line: click.echo(line, err=True))
    ctx.exit(code)
