"""``loopgap recompute``: plan (pure) and execute (IO) the metric, aggregation and correlation stages.

The plan compares, per ingested episode, a fingerprint (episode id + metric configuration hash + stage code
version) with the one recorded when its metrics were last written, so an unchanged store recomputes no
episode and a changed configuration recomputes every one. Each episode's outputs are written under a
temporary name and renamed into place; the fingerprint file is written last, so a run killed half-way
leaves stale episodes that the next run recomputes. The aggregation and correlation stages are cheap and
always rerun over the whole store. The run holds the store's lock.

Outputs: ``derived/episode_metrics/model=<m>/<episode_id>.parquet``, the episode's matches beside them in
``derived/_matches/`` (``.npz``, read back by :func:`load_matches`), ``derived/model_metrics`` and
``derived/correlations``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import orjson
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from loopgap._procs import die_with
from loopgap.config import AppConfig, MetricsConfig
from loopgap.errors import StoreError
from loopgap.pipeline import stages
from loopgap.pipeline.correlate import StudyResult, run_study
from loopgap.pipeline.metrics import Matches
from loopgap.pipeline.metrics.matching import DetMatches, GtMatches
from loopgap.store import open_store, refresh_catalog, write_table
from loopgap.store.io import atomic_write_bytes
from loopgap.store.layout import part_path, table_dir
from loopgap.store.lock import store_lock

STATE_FILE = "_state/episode_metrics.json"
MATCHES_DIR = "_matches"

ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class Task:
    """One episode whose metrics must be (re)computed."""

    episode_id: str
    model: str
    route_id: int
    fingerprint: str


@dataclass(frozen=True)
class Plan:
    """What a recompute will do."""

    tasks: tuple[Task, ...]
    up_to_date: int
    removed: tuple[str, ...]
    config_hash: str


@dataclass(frozen=True)
class Study:
    """The study computed from a store: the aggregates and the correlations."""

    aggregates: stages.Aggregates
    result: StudyResult


@dataclass
class RecomputeReport:
    """What a recompute did."""

    plan: Plan
    computed: int = 0
    seconds: float = 0.0
    models: int = 0
    correlations: int = 0
    excluded: int = 0
    dry_run: bool = False
    rows: dict[str, int] = field(default_factory=dict)
    note: str = ""
    #: The study the correlations were computed from (None on a dry run or with too few models).
    study: Study | None = None


def fingerprint(episode_id: str, config_hash: str) -> str:
    """The fingerprint of an episode's metrics."""
    return f"{episode_id}:{config_hash}"


def plan(episodes: pl.DataFrame, state: Mapping[str, str], present: set[str], cfg: MetricsConfig,
         *, force: bool = False) -> Plan:
    """Which episodes need their metrics (re)computed (pure).

    Args:
        episodes: The ``episodes`` table (episode_id, model, route_id).
        state: Fingerprints recorded by the last run, by episode id.
        present: Episode ids whose ``episode_metrics`` part exists.
        cfg: The metric configuration.
        force: Recompute every episode.

    Returns:
        The plan.
    """
    chash = stages.config_hash(cfg)
    tasks = []
    ids = set()
    for row in episodes.select("episode_id", "model", "route_id").sort("model", "route_id", "episode_id").iter_rows():
        eid, model, route = row
        ids.add(eid)
        fp = fingerprint(eid, chash)
        if force or state.get(eid) != fp or eid not in present:
            tasks.append(Task(eid, model, int(route), fp))
    removed = tuple(sorted(set(state) - ids))
    return Plan(tuple(tasks), len(ids) - len(tasks), removed, chash)


# --- matches cache ----------------------------------------------------------------------------------------


def matches_path(root: str | Path, model: str, episode_id: str) -> Path:
    """Where an episode's matches are cached."""
    part = part_path(root, "episode_metrics", episode_id, {"model": model})
    return Path(root) / "derived" / MATCHES_DIR / part.parent.name / f"{episode_id}.npz"


def save_matches(path: Path, m: Matches) -> None:
    """Write matches atomically as a compressed ``.npz``."""
    arrays = {f"det__{f.name}": getattr(m.det, f.name) for f in dataclasses.fields(DetMatches)}
    arrays.update({f"gt__{f.name}": getattr(m.gt, f.name) for f in dataclasses.fields(GtMatches)})
    arrays["meta"] = np.frombuffer(json.dumps({"slices": m.slices, "classes": m.classes}).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_matches(path: str | Path) -> Matches:
    """Read matches written by :func:`save_matches` (per-detection and per-ground-truth arrays)."""
    with np.load(path) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        det = DetMatches(**{f.name: z[f"det__{f.name}"] for f in dataclasses.fields(DetMatches)})
        gt = GtMatches(**{f.name: z[f"gt__{f.name}"] for f in dataclasses.fields(GtMatches)})
    return Matches(det=det, gt=gt, slices=tuple(meta["slices"]), classes=tuple(meta["classes"]))


# --- execution --------------------------------------------------------------------------------------------


def _read_part(root: str, table: str, model: str, episode_id: str) -> pa.Table:
    path = part_path(root, table, episode_id, {"model": model})
    if not path.is_file():
        from loopgap.store.schemas import spec

        return spec(table).schema.empty_table()
    return pq.read_table(path)


def _run_task(root: str, task: Task, cfg: MetricsConfig) -> int:
    """Compute and write one episode's metrics and matches; returns the number of rows."""
    result = stages.episode_metrics(
        episode_id=task.episode_id, model=task.model, route_id=task.route_id,
        ground_truth=_read_part(root, "ground_truth", task.model, task.episode_id),
        detections=_read_part(root, "detections", task.model, task.episode_id),
        waypoints=_read_part(root, "waypoints", task.model, task.episode_id),
        cfg=cfg,
    )
    save_matches(matches_path(root, task.model, task.episode_id), result.matches)
    write_table(root, "episode_metrics", result.rows, name=task.episode_id, partition={"model": task.model})
    return result.rows.num_rows


def _read_state(root: Path) -> dict[str, str]:
    path = root / "derived" / STATE_FILE
    try:
        data = orjson.loads(path.read_bytes())
    except (OSError, orjson.JSONDecodeError):
        return {}
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


def _write_state(root: Path, state: Mapping[str, str]) -> None:
    atomic_write_bytes(root / "derived" / STATE_FILE,
                       orjson.dumps(dict(sorted(state.items())), option=orjson.OPT_INDENT_2))


def _present(root: Path) -> dict[str, Path]:
    d = table_dir(root, "episode_metrics")
    return {p.stem: p for p in d.glob("*/*.parquet")} if d.is_dir() else {}


def _episodes(root: Path) -> pl.DataFrame:
    store = open_store(root)
    return store.table("episodes").collect()


def build_aggregates(root: str | Path, cfg: AppConfig) -> stages.Aggregates:
    """Aggregate the stored episode metrics and outcomes per model and per route (no writes).

    Raises:
        StoreError: The store has no episode metrics for the current configuration.
    """
    root = Path(root)
    store = open_store(root)
    chash = stages.config_hash(cfg.metrics)
    rows = store.table("episode_metrics").filter(pl.col("config_hash") == chash).collect()
    if rows.is_empty():
        raise StoreError(root, "no episode metrics for the current configuration; run `loopgap recompute`")
    episodes = store.table("episodes").collect()
    with_rows = set(rows["episode_id"].unique().to_list())
    matches = {}
    for eid, model in episodes.select("episode_id", "model").iter_rows():
        path = matches_path(root, model, eid)
        if eid in with_rows and path.is_file():
            matches[eid] = load_matches(path)
    return stages.aggregate(episodes=episodes, episode_rows=rows, outcomes=store.table("outcomes").collect(),
                            matches=matches, cfg=cfg.metrics)


#: Fewer models than this give no correlation (Pearson's r of 2 points is always +-1).
MIN_MODELS = 3


def build_study(root: str | Path, cfg: AppConfig) -> Study:
    """Aggregate the store and run the correlations (no writes).

    Raises:
        StoreError: No episode metrics (run ``loopgap recompute``) or fewer than 3 usable models.
    """
    agg = build_aggregates(root, cfg)
    if agg.models.n_models < MIN_MODELS:
        raise StoreError(root, f"correlations need at least {MIN_MODELS} models with complete episodes and "
                         f"outcomes, found {agg.models.n_models}")
    return Study(agg, run_study(agg.models, cfg.correlate, agg.routes))


@dataclass(frozen=True)
class StoreStatus:
    """What is in a store and what is stale (``loopgap status``)."""

    root: Path
    rows: dict[str, int]
    files_by_status: dict[str, int]
    quarantined: tuple[tuple[str, str], ...]
    plan: Plan | None
    has_correlations: bool


def store_status(root: str | Path, cfg: AppConfig) -> StoreStatus:
    """Row counts, manifest statuses and the recompute plan, without writing anything.

    Raises:
        StoreError: No such store.
    """
    root = Path(root)
    if not root.is_dir():
        raise StoreError(root, "no such store; create it with `loopgap ingest LOGS --store ...`")
    store = open_store(root)
    entries = store.manifest().entries.values()
    by_status: dict[str, int] = {}
    for e in entries:
        by_status[e.status] = by_status.get(e.status, 0) + 1
    quarantined = tuple(sorted((e.path, e.error) for e in entries if e.status == "quarantined"))
    episodes = _episodes(root)
    the_plan = plan(episodes, _read_state(root), set(_present(root)), cfg.metrics) if episodes.height else None
    rows = store.row_counts()
    return StoreStatus(root, rows, by_status, quarantined, the_plan, rows.get("correlations", 0) > 0)


def recompute(
    root: str | Path,
    cfg: AppConfig,
    *,
    jobs: int = 1,
    dry_run: bool = False,
    force: bool = False,
    progress: ProgressFn | None = None,
) -> RecomputeReport:
    """Bring ``episode_metrics``, ``model_metrics`` and ``correlations`` up to date.

    Args:
        root: Store root.
        cfg: The configuration.
        jobs: Worker processes for the per-episode stage; 0 means one per core.
        dry_run: Only plan.
        force: Recompute every episode.
        progress: Called as ``progress(done, total)`` after each episode.

    Returns:
        What was planned and done.

    Raises:
        StoreError: No such store, no episodes, or another process holds the lock.
    """
    t0 = time.perf_counter()
    root = Path(root)
    if not root.is_dir():
        raise StoreError(root, "no such store; create it with `loopgap ingest LOGS --store ...`")
    with store_lock(root):
        episodes = _episodes(root)
        if episodes.is_empty():
            raise StoreError(root, "the store holds no episodes; run `loopgap ingest` first")
        state = _read_state(root)
        present = _present(root)
        the_plan = plan(episodes, state, set(present), cfg.metrics, force=force)
        report = RecomputeReport(plan=the_plan, dry_run=dry_run)
        if dry_run:
            return report
        for eid in the_plan.removed:
            if eid in present:
                present[eid].unlink(missing_ok=True)
            state.pop(eid, None)
        done = 0
        workers = jobs if jobs > 0 else (os.cpu_count() or 1)
        tasks = list(the_plan.tasks)
        if workers <= 1 or len(tasks) <= 1:
            for t in tasks:
                _run_task(str(root), t, cfg.metrics)
                state[t.episode_id] = t.fingerprint
                done += 1
                if progress:
                    progress(done, len(tasks))
        else:
            # Not fork: the parent may hold polars, DuckDB or torch thread pools, which do not survive a fork
            # (the children deadlock). A forkserver that preloads this module starts workers quickly.
            ctx = get_context("forkserver")
            ctx.set_forkserver_preload(["loopgap.pipeline.runner"])
            with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx,
                                     initializer=die_with, initargs=(os.getpid(),)) as pool:
                futures = {pool.submit(_run_task, str(root), t, cfg.metrics): t for t in tasks}
                for fut, t in futures.items():
                    fut.result()
                    state[t.episode_id] = t.fingerprint
                    done += 1
                    if progress:
                        progress(done, len(tasks))
        _write_state(root, state)
        report.computed = done

        agg = build_aggregates(root, cfg)
        write_table(root, "model_metrics", agg.model_metrics, name="model_metrics")
        report.models = agg.models.n_models
        report.excluded = len(agg.excluded)
        report.rows = {"model_metrics": agg.model_metrics.num_rows}
        if agg.models.n_models >= MIN_MODELS:
            result = run_study(agg.models, cfg.correlate, agg.routes)
            report.study = Study(agg, result)
            corr = stages.correlations_table(result, cfg.correlate, the_plan.config_hash)
            write_table(root, "correlations", corr, name="correlations")
            report.correlations = corr.num_rows
            report.rows["correlations"] = corr.num_rows
        else:
            report.note = (f"correlations skipped: {agg.models.n_models} usable model(s), at least {MIN_MODELS} "
                           "are needed")
        refresh_catalog(root)
    report.seconds = time.perf_counter() - t0
    return report
