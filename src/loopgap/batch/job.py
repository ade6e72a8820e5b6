"""The batch job: ingest what arrived, recompute what is stale, publish the report, record the run.

One run, under the store's lock from start to end (a second run waits with ``wait=True`` or fails at once
with a message naming the holder):

1. **ingest**: the new and changed logs of ``[ingest] log_dirs`` (unchanged files are skipped by path, size
   and mtime without being read, so a run with nothing new lists the directories and stops there);
2. **match**, **episode_metrics**, **aggregate**, **correlate**: :func:`loopgap.pipeline.runner.recompute`,
   which runs only the stages whose fingerprint (code version, configuration slice, inputs) changed;
3. **report**: the report of ``<store>/<[report] out_dir>``, rendered when its fingerprint (the aggregate and
   correlate states it is drawn from, the ``[report]`` and ``[correlate]`` configuration, its code version)
   differs from the last published one, or the report is missing. It is built in a fresh directory and
   published by swapping a symlink (:func:`publish_dir`), so a reader sees the old report or the new one,
   whole. A killed run leaves an unpublished directory, which the next publish removes.

``should_stop`` is asked between the stages; when it says True the run ends there with status ``stopped``
(what finished is kept and recorded; the next run goes on from there). Every run that is not a dry run
appends one record to ``<store>/runs/`` (:mod:`loopgap.store.runs`), also when it fails.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

from loopgap.config import AppConfig
from loopgap.errors import ConfigError, LoopgapError, StoreError
from loopgap.ingest import IngestReport, ingest_paths
from loopgap.ingest.plan import sort_inputs, walk
from loopgap.pipeline.correlations import CorrelationStudy
from loopgap.pipeline.plan import MIN_MODELS, stage, stale_lines
from loopgap.pipeline.runner import Analysis, RecomputeReport, build_aggregates, current_plan, recompute
from loopgap.pipeline.stages import Aggregates
from loopgap.store.lock import store_lock
from loopgap.store.manifest import DerivedState, Manifest
from loopgap.store.runs import RunRecord, append_run, new_run_id, utc_stamp

if TYPE_CHECKING:
    from loopgap.report import ReportFiles

__all__ = ["JOB_STAGES", "REPORT_VERSION", "JobReport", "StoreReport", "publish_dir", "report_line", "run_job",
           "sweep_unpublished", "write_store_report"]

#: The job's stages in order; ``--force`` takes any of them but ingest (a log's content is its identity).
JOB_STAGES = ("ingest", "match", "episode_metrics", "aggregate", "correlate", "report")
#: Bump when the report's files change for the same inputs: the next run publishes it again.
REPORT_VERSION = "1"


@dataclass(kw_only=True)
class JobReport:
    """What one run of the job did.

    Attributes:
        status: ``ok``, or ``stopped`` when ``should_stop`` ended it between two stages.
        ran: The stages that ran, in order.
        record: The run record appended to ``<store>/runs/`` (on a dry run one with status ``dry-run``, not
            written).
        ingest: The ingest step's report (None without ``[ingest] log_dirs``).
        recompute: The recompute step's report (None if the run stopped before it).
        report_dir: Where the report is published (None if it was not written in this run).
        pending: On a dry run: the log files the ingest step would read.
        seconds: Wall time.
    """

    status: str
    record: RunRecord
    ran: tuple[str, ...] = ()
    ingest: IngestReport | None = None
    recompute: RecomputeReport | None = None
    report_dir: Path | None = None
    pending: int = 0
    seconds: float = 0.0


@dataclass(kw_only=True)
class StoreReport:
    """The report of a store, as :func:`write_store_report` wrote it.

    Attributes:
        files: What was written.
        aggregates: The per-model tables it shows.
        study: The correlations it shows (None: too few models with outcomes, or none, open-loop evaluation).
        stale: One line per stale cause (empty when the store was recomputed since it last changed).
    """

    files: ReportFiles
    aggregates: Aggregates
    study: CorrelationStudy | None
    stale: list[str]


def write_store_report(root: str | Path, cfg: AppConfig, out_dir: str | Path, *,
                       analysis: Analysis | None = None) -> StoreReport:
    """Render the report of the store at ``root`` into ``out_dir`` (``loopgap report`` and the job's report stage).

    Args:
        root: Store root.
        cfg: The configuration.
        out_dir: Output directory.
        analysis: The aggregates and correlations a recompute of this run made; None reads and computes them
            from the store.
    """
    # Here, not at module level: a run with nothing to publish should not pay for matplotlib.
    from loopgap.report import render_offline_report, render_report

    root = Path(root)
    if analysis is None:
        agg = build_aggregates(root, cfg)
        corr = stage("correlate").fn(model_metrics=agg, cfg=cfg.correlate)
        study = None if corr is None else corr.value
    else:
        agg, study = analysis.aggregates, analysis.result
    plan = current_plan(root, cfg)
    stale = stale_lines(plan) if plan is not None else []
    if study is None:
        # Open-loop evaluation (no outcomes) or too few models with one: the offline metrics, and why alone.
        files = render_offline_report(agg.evaluated, agg.coverage, out_dir, min_models=MIN_MODELS,
                                      excluded=agg.excluded, stale=stale)
    else:
        files = render_report(agg.models, study, out_dir, cfg.report, excluded=agg.excluded,
                              correlate_cfg=cfg.correlate, stale=stale, evaluated=agg.evaluated)
    return StoreReport(files=files, aggregates=agg, study=study, stale=stale)


def publish_dir(target: Path, build: Callable[[Path], object]) -> None:
    """Build a directory with ``build(path)`` and publish it at ``target`` in one atomic step.

    ``target`` becomes a symlink to a hidden sibling ``.<name>.<id>`` holding the new content; the link is
    swapped with ``os.replace``, so a reader opening ``target/...`` gets the old version or the new one, whole.
    Older versions and the leftovers of a killed build are removed afterwards. A plain directory at
    ``target`` (``loopgap report``'s output, or an older loopgap's) is moved aside first: the one moment
    without a report, once.
    """
    parent = target.parent
    parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:12]
    version = parent / f".{target.name}.{tag}"
    build(version)
    link = parent / f".{target.name}.link-{tag}"
    link.symlink_to(version.name)
    if target.is_dir() and not target.is_symlink():
        target.rename(parent / f".{target.name}.old-{tag}")
    link.replace(target)
    sweep_unpublished(target)


def sweep_unpublished(target: Path) -> int:
    """Remove the hidden siblings of ``target`` that it does not point to: older versions, and the builds,
    links and set-aside directories of a killed :func:`publish_dir`. Returns how many went."""
    # Compared as absolute paths, links not followed: glob yields paths as relative as ``target`` is, and a
    # resolved target never equalled them for a relative store root (the published version was removed).
    current = (target.parent / target.readlink()).absolute() if target.is_symlink() else None
    gone = 0
    for old in target.parent.glob(f".{target.name}.*"):
        if old.absolute() == current:
            continue
        if old.is_symlink() or old.is_file():
            old.unlink(missing_ok=True)
        else:
            shutil.rmtree(old, ignore_errors=True)
        gone += 1
    return gone


def _report_fingerprint(root: Path, cfg: AppConfig) -> str:
    state = DerivedState(root)
    doc = {"version": REPORT_VERSION, "report": asdict(cfg.report), "correlate": asdict(cfg.correlate),
           "aggregate": state.read("aggregate"), "correlated": state.read("correlate")}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _log_dirs(cfg: AppConfig) -> list[Path]:
    dirs = [Path(d).expanduser() for d in cfg.ingest.log_dirs]
    for d in dirs:
        if not d.is_dir():
            raise ConfigError("ingest.log_dirs", f"{d} is not a directory")
    return dirs


def _now() -> datetime:
    return datetime.now(UTC)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().replace("\n", " ") or type(exc).__name__
    return text if isinstance(exc, LoopgapError) else f"{type(exc).__name__}: {text}"


def run_job(root: str | Path, cfg: AppConfig, *, jobs: int = 1, force: str | None = None, dry_run: bool = False,
            wait: bool = False, trigger: str = "recompute", should_stop: Callable[[], bool] = lambda: False,
            progress: Callable[[str, int, int], None] | None = None) -> JobReport:
    """Run the batch job once (module docstring).

    Args:
        root: Store root.
        cfg: The configuration.
        jobs: Worker processes for ingest and the per-episode stages; 0 means one per core.
        force: A stage of :data:`JOB_STAGES` (but ingest) to rerun even if up to date, or ``all``.
        dry_run: Only say what would run (nothing is written, no run record).
        wait: Wait for the store's lock instead of failing when another process holds it.
        trigger: What started the run, for its record (``recompute``, ``schedule``).
        should_stop: Asked between stages; True ends the run there (status ``stopped``).
        progress: Called as ``progress(step, done, total)`` (step ``ingest`` per file, ``recompute`` per
            episode).

    Returns:
        What ran.

    Raises:
        ConfigError: A bad ``force`` or a log directory that is not one.
        StoreError: No store and nothing to ingest, or the lock is held (``wait=False``; no run is recorded:
            the holder's run is the one running).
        LoopgapError: Whatever a stage raises; the run is recorded as failed first.
    """
    if force is not None and force != "all" and (force not in JOB_STAGES or force == "ingest"):
        raise ConfigError("--force", f"no stage {force!r}; one of: all, {', '.join(JOB_STAGES[1:])}")
    t0 = time.perf_counter()
    root = Path(root)
    dirs = _log_dirs(cfg)
    if not root.is_dir() and not dirs:
        raise StoreError(root, "no such store; ingest logs first (`loopgap ingest LOGS --store ...`) or name log "
                               "directories in [ingest] log_dirs")
    if dry_run:
        return _dry_run(root, cfg, dirs, t0, force, trigger)
    started = _now()
    out = JobReport(status="ok", record=_record(started, trigger, "running", (), {}, 0, None))
    ran: list[str] = []
    rows: dict[str, int] = {}
    error: str | None = None
    with store_lock(root, wait=wait):
        try:
            if dirs:
                out.ingest = ingest_paths(list(dirs), root, jobs=jobs, adapter_topics=cfg.ingest.adapter_topics,
                                          limits=cfg.ingest, executor=cfg.executor,
                                          progress=None if progress is None else
                                          (lambda done, total, _o: progress("ingest", done, total)))
                stored = out.ingest.count("ingested") + out.ingest.count("replaced")
                if stored:
                    ran.append("ingest")
                    rows["ingested"] = stored
            if should_stop():
                out.status = "stopped"
            else:
                rc = out.recompute = recompute(
                    root, cfg, jobs=jobs, force=_pipeline_force(force),
                    progress=None if progress is None else (lambda d, t: progress("recompute", d, t)),
                    should_stop=should_stop)
                if rc.computed:
                    ran += [s for s in ("match", "episode_metrics") if any(s in t.stages for t in rc.plan.tasks)]
                ran += [s for s in rc.plan.store_stages if s not in rc.stopped]
                rows.update(rc.rows)
                if rc.stopped or should_stop():
                    out.status = "stopped"
                else:
                    out.report_dir = _report_stage(root, cfg, rc, force=force in ("report", "all"))
                    if out.report_dir is not None:
                        ran.append("report")
        except BaseException as exc:  # recorded, then raised on: a failed run is a run too
            error = _one_line(exc)
            raise
        finally:
            computed = 0 if out.recompute is None else out.recompute.computed
            out.record = dataclasses.replace(out.record, ended_at=utc_stamp(_now()),
                                             status="failed" if error else out.status, ran=tuple(ran), rows=dict(rows),
                                             ingested=rows.get("ingested", 0), computed=computed, error=error)
            out.ran = tuple(ran)
            out.seconds = time.perf_counter() - t0
            append_run(root, out.record)
    return out


def _record(started: datetime, trigger: str, status: str, ran: tuple[str, ...], rows: dict[str, int],
            computed: int, error: str | None) -> RunRecord:
    return RunRecord(run_id=new_run_id(started), trigger=trigger, started_at=utc_stamp(started),
                     ended_at=utc_stamp(_now()), status=status, ran=ran, rows=dict(rows),
                     ingested=rows.get("ingested", 0), computed=computed, error=error, host=socket.gethostname(),
                     pid=os.getpid())


def _pipeline_force(force: str | None) -> bool | str:
    """What ``recompute`` is told to force: every stage, one of its stages, or none (``report`` is the job's)."""
    if force == "all":
        return True
    return force if force is not None and force not in ("ingest", "report") else False


def _dry_run(root: Path, cfg: AppConfig, dirs: list[Path], t0: float, force: str | None, trigger: str
             ) -> JobReport:
    """What a run would do; writes nothing (not even a lock file into a store that does not exist yet)."""
    out = JobReport(status="ok", record=_record(_now(), trigger, "dry-run", (), {}, 0, None))
    if dirs:
        known = Manifest(root).by_path() if root.is_dir() else {}
        inputs = sort_inputs(walk(list(dirs)), known)
        out.pending = len(inputs.logs) + len(inputs.boards)
    if root.is_dir() and Manifest(root).entries:
        out.recompute = recompute(root, cfg, dry_run=True, force=_pipeline_force(force))
    out.seconds = time.perf_counter() - t0
    return out


def report_line(root: str | Path, cfg: AppConfig) -> str:
    """One line on the published report for ``loopgap status``: where it is, and whether the next run of the
    job writes it again (reads only)."""
    root = Path(root)
    target = root / cfg.report.out_dir
    if not (target / "report.html").is_file():
        return f"report: not published yet ({target}); `loopgap recompute` writes it"
    if DerivedState(root).read("report").get("fingerprint") != _report_fingerprint(root, cfg):
        return f"report: {target / 'report.html'} is older than the store's results; `loopgap recompute` renews it"
    return f"report: {target / 'report.html'} (up to date)"


def _report_stage(root: Path, cfg: AppConfig, rc: RecomputeReport, *, force: bool) -> Path | None:
    """Publish the report if its fingerprint changed or it is missing; the published directory, or None."""
    target = root / cfg.report.out_dir
    state = DerivedState(root)
    fp = _report_fingerprint(root, cfg)
    if not force and state.read("report").get("fingerprint") == fp and (target / "report.html").is_file():
        sweep_unpublished(target)  # what a run killed while publishing left
        return None
    publish_dir(target, lambda d: write_store_report(root, cfg, d, analysis=rc.analysis))
    state.write("report", {"fingerprint": fp})
    return target
