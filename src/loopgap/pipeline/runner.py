"""``loopgap recompute``: execute the plan of :mod:`loopgap.pipeline.plan` over a store (the IO side).

The stages are data (:data:`~loopgap.pipeline.plan.STAGES`); :func:`~loopgap.pipeline.plan.plan` says, purely,
which per-episode stages must run for which episodes, by comparing fingerprints with those recorded in the
manifest (:class:`~loopgap.store.manifest.DerivedState`). Here each task reads its episode's input parts,
runs its stages in order (in worker processes with ``--jobs``), and writes each output part under a
temporary name renamed into place; the fingerprints are recorded after the parts, so a run killed half-way
leaves stale episodes that the next run recomputes. The store-wide stages (aggregate, correlate) then run
over the whole store, those whose inputs changed since the last run (the plan says which and why), and
record what they read in ``manifest/derived/<stage>.json``. The run holds the store's lock; it first
upgrades a store written by an older schema version (:mod:`loopgap.ingest.upgrade`).

Outputs: ``derived/matches/model=<m>/<episode_id>.parquet``, ``derived/episode_metrics/model=<m>/...``,
``derived/model_metrics`` and ``derived/correlations``; fingerprints in ``manifest/derived/<stage>.json``.
Nothing else: a store written by an older recompute (``derived/_state``, ``derived/_matches``) is
recomputed in full and those files are removed.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from loopgap.config import AppConfig
from loopgap.errors import StoreError
from loopgap.executors import open_executor, uses_cluster
from loopgap.ingest.upgrade import outdated_message, upgrade_store
from loopgap.pipeline import stages
from loopgap.pipeline.correlations import CorrelationStudy
from loopgap.pipeline.coverage import Coverage
from loopgap.pipeline.match_table import REBUILD_COLUMNS
from loopgap.pipeline.plan import MIN_MODELS, STAGES, Plan, StageResult, Task, episode_stages, plan, stage
from loopgap.store import open_store, packs, refresh_catalog, write_table
from loopgap.store.heal import heal_derived
from loopgap.store.io import group_starts, row_groups_of
from loopgap.store.layout import legacy_derived_paths, table_files
from loopgap.store.lock import store_lock
from loopgap.store.manifest import DerivedState, Manifest
from loopgap.store.schemas import polars_schema, spec

ProgressFn = Callable[[int, int], None]

__all__ = ["MIN_MODELS", "Analysis", "Plan", "RecomputeReport", "Task", "build_aggregates", "build_study",
           "current_plan", "recompute", "store_plan", "stored_episodes"]


@dataclass(frozen=True, kw_only=True)
class Analysis:
    """What a store's study comes to: the aggregates (per-model table, model_metrics rows, excluded episodes)
    and the correlations computed from them.

    Attributes:
        aggregates: The aggregate stage's output.
        result: The correlate stage's output (what the report renders).
    """

    aggregates: stages.Aggregates
    result: CorrelationStudy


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
    #: Store-wide stages not run because nothing they read changed since the last recompute.
    skipped: tuple[str, ...] = ()
    #: Manifest entries upgraded from an older schema version first.
    upgraded: int = 0
    #: Partitions packed at the end (:func:`loopgap.store.packs.compact`).
    packed: int = 0
    #: The aggregates and correlations computed (None on a dry run or with too few models).
    analysis: Analysis | None = None
    #: What the aggregates rest on (None when the aggregate stage did not run).
    coverage: Coverage | None = None
    #: ``should_stop`` ended the run early; these store-wide stages were left for the next run.
    stopped: tuple[str, ...] = ()


# --- per-episode stages -----------------------------------------------------------------------------------


def _run_task(root: str, task: Task, cfg: AppConfig, stored: Mapping[str, packs.Location | None],
              readers: dict[str, packs.Reader] | None = None) -> int:
    """Run one episode's stages in order, writing each output part; returns the rows written.

    A stage reads the outputs of the stages before it in this task from memory, anything else from where
    ``stored`` says the episode's rows of that table are (None: the episode has none), through ``readers``
    (one per table, kept across the tasks of a batch) if given.
    """
    made: dict[str, pa.Table] = {}
    rows = 0
    for name in task.stages:
        st = stage(name)
        inputs = {t: made[t] if t in made else _read_stored(t, stored.get(t), readers) for t in st.inputs}
        out = st.fn(episode_id=task.episode_id, model=task.model, route_id=task.route_id,
                    cfg=getattr(cfg, st.config_slice), **inputs)
        write_table(root, st.output, out, name=task.episode_id, partition={"model": task.model})
        made[st.output] = out
        rows += out.num_rows
    return rows


def _read_stored(table: str, loc: packs.Location | None, readers: dict[str, packs.Reader] | None = None
                 ) -> pa.Table:
    if loc is None:
        return spec(table).schema.empty_table()
    if readers is None:
        return packs.read(loc, table)
    if table not in readers:
        readers[table] = packs.Reader(table)
    return readers[table].read(loc)


def _run_batch(root: str, batch: Sequence[tuple[Task, Mapping[str, packs.Location | None]]], cfg: AppConfig) -> int:
    """Run tasks one after another with one reader per table: tasks in storage order decode each of their
    packs' row groups once, where one task each decoded its whole group (about ten episodes' rows of a
    Longest6 store's base tables) for its own."""
    readers: dict[str, packs.Reader] = {}
    return sum(_run_task(root, task, cfg, inputs, readers) for task, inputs in batch)


def _storage_order(task: Task, inputs: Mapping[str, packs.Location | None]) -> tuple[str, str]:
    """Where a task's first input lies (:func:`~loopgap.store.packs.storage_order`)."""
    return packs.storage_order(task.episode_id, next((inputs[t] for t in sorted(inputs) if inputs[t] is not None),
                                                     None))


def _task_inputs(root: Path, tasks: list[Task]) -> list[dict[str, packs.Location | None]]:
    """Per task, where its episode's rows of each table its stages read are (read once for all tasks)."""
    tables = {t for task in tasks for name in task.stages for t in stage(name).inputs}
    where = {t: packs.locations(root, t) for t in sorted(tables)}
    return [{t: where[t].get(task.episode_id) for t in tables} for task in tasks]


def _recorded(root: Path) -> dict[str, dict[str, str]]:
    state = DerivedState(root)
    return {s.name: state.read(s.name) for s in episode_stages()}


def _present(root: Path) -> dict[str, dict[str, packs.Location]]:
    """Per per-episode output table, where each episode's rows are (a loose part or a pack's range)."""
    return {s.output: packs.locations(root, s.output) for s in episode_stages()}


def stored_episodes(root: Path) -> pl.DataFrame:
    """The store's ``episodes`` table."""
    store = open_store(root)
    return store.table("episodes").collect()


def _sources(manifest: Manifest) -> dict[str, dict[str, str]]:
    """Per base table, its parts' state by source id: the schema version each was written with (a part
    changes only with its source's content, which the source id is, or when an upgrade rewrites it)."""
    out: dict[str, dict[str, str]] = {}
    for e in manifest.entries.values():
        if e.status != "quarantined":
            for table, _ in e.parts:
                out.setdefault(table, {})[e.source_id] = f"v{e.schema_version}"
    return out


def store_plan(root: Path, episodes: pl.DataFrame, cfg: AppConfig, *, force: bool | str = False) -> Plan:
    """The plan of a recompute of ``episodes`` now (reads the store's state, writes nothing)."""
    present = {t: set(parts) for t, parts in _present(root).items()}
    state = DerivedState(root)
    store = [s for s in STAGES if s.scope == "store"]
    for s in store:
        present[s.output] = {p.stem for p in table_files(root, s.output)}
    # A store an older recompute wrote has its fingerprints elsewhere and no matches table: it reads as
    # having none, so every episode is recomputed.
    return plan(episodes, _recorded(root), present, cfg, force=force, sources=_sources(Manifest(root)),
                store_state={s.name: state.read(s.name) for s in store})


# --- store-wide stages ------------------------------------------------------------------------------------


def _store_inputs(root: Path, names: tuple[str, ...], cfg: AppConfig, made: Mapping[str, Any]) -> dict[str, Any]:
    """The inputs of a store-wide stage: a result of this run where there is one, else read from the store.

    ``episode_metrics`` and ``matches`` are those of the current metric configuration; ``matches`` maps the
    episodes that have metrics to their rows.

    Raises:
        StoreError: The store has no episode metrics for the current configuration.
    """
    store = open_store(root)
    chash = stages.config_hash(cfg.metrics)
    out: dict[str, Any] = {}
    for name in names:
        if name in made:
            out[name] = made[name]
        elif name == "episode_metrics":
            rows = store.table(name).filter(pl.col("config_hash") == chash).collect()
            if rows.is_empty():
                raise StoreError(root, "no episode metrics for the current configuration; run `loopgap recompute`")
            out[name] = rows
        elif name == "matches":
            with_rows = set(out["episode_metrics"]["episode_id"].unique().to_list()) \
                if "episode_metrics" in out else None
            where = {eid: loc for eid, loc in _present(root)["matches"].items()
                     if (with_rows is None or eid in with_rows) and _written_with(loc, chash)}
            out[name] = _Parts(where, REBUILD_COLUMNS)
        elif spec(name).kind == "base":
            # Rows of an older schema would read with nulls (outcomes.recorded_at), which change the winner.
            old = outdated_message(store.manifest())
            if old:
                raise StoreError(root, old)
            out[name] = store.table(name).collect()
        else:
            raise StoreError(root, f"{name} is read from the stage that writes it in the same run")
    return out


class _Parts(Mapping[str, pa.Table]):
    """Per-episode rows by episode id, each read when it is looked up, so that a stage that turns every
    episode's rows into something smaller (the aggregate stage rebuilds the matches) never holds all of them.
    Iterated in storage order, file by file and each file's members in id order, a pack's row groups are each
    decoded once (:class:`~loopgap.store.packs.Reader`)."""

    def __init__(self, where: Mapping[str, packs.Location], columns: tuple[str, ...], table: str = "matches") -> None:
        # Not in id order: ids are hashes, so that order visits the models' packs in turn, and a clustered
        # pack's groups were decoded five times over (101 s of the aggregate stage on a Longest6 store).
        self._where = dict(sorted(where.items(), key=lambda kv: packs.storage_order(*kv)))
        self._reader = packs.Reader(table, columns)

    def __getitem__(self, key: str) -> pa.Table:
        # Give back what decoding the previous part left in the allocator's caches (mimalloc keeps it: +80 MB
        # of resident memory on 20 episodes of 8,000 rows, for 11 MB of rebuilt matches).
        pa.default_memory_pool().release_unused()
        return self._reader.read(self._where[key])

    def __iter__(self) -> Iterator[str]:
        return iter(self._where)

    def __len__(self) -> int:
        return len(self._where)


def _written_with(loc: packs.Location, chash: str) -> bool:
    """Whether an episode's rows are of the configuration ``chash`` (from the footer's statistics of the row
    groups holding them, else from the column itself; no rows are rows of any configuration)."""
    meta = pq.ParquetFile(loc.path).metadata
    ranges = loc.rows if loc.rows is not None else ((0, meta.num_rows),)
    starts = group_starts(meta)
    groups = {g for a, b in ranges for g in row_groups_of(starts, a, b)}
    if not groups:
        return True
    col = meta.schema.names.index("config_hash")
    stats = [meta.row_group(i).column(col).statistics for i in sorted(groups)]
    if all(st is not None and st.has_min_max and st.min == st.max == chash for st in stats):
        return True
    if loc.rows is None:
        return False
    # A row group of a pack can hold several episodes' rows: read this one's.
    values = packs.read(loc, "matches", ["config_hash"]).column(0)
    return bool(pc.all(pc.equal(values, chash)).as_py())


def _run_store_stage(root: Path, name: str, cfg: AppConfig, made: dict[str, Any]) -> StageResult | None:
    st = stage(name)
    result: StageResult | None = st.fn(cfg=getattr(cfg, st.config_slice), **_store_inputs(root, st.inputs, cfg, made))
    if result is not None:
        made[st.output] = result.value
    return result


def build_aggregates(root: str | Path, cfg: AppConfig) -> stages.Aggregates:
    """Aggregate the stored episode metrics, matches and outcomes per model and per route (no writes).

    Raises:
        StoreError: The store has no episode metrics for the current configuration.
    """
    result = _run_store_stage(Path(root), "aggregate", cfg, {})
    assert result is not None
    agg: stages.Aggregates = result.value
    return agg


def build_study(root: str | Path, cfg: AppConfig) -> Analysis:
    """Aggregate the store and run the correlations (no writes).

    Raises:
        StoreError: No episode metrics (run ``loopgap recompute``) or fewer than 3 usable models.
    """
    made: dict[str, Any] = {}
    _run_store_stage(Path(root), "aggregate", cfg, made)
    agg: stages.Aggregates = made[stage("aggregate").output]
    corr = _run_store_stage(Path(root), "correlate", cfg, made)
    if corr is None:
        raise StoreError(root, f"correlations need at least {MIN_MODELS} models with complete episodes and "
                         f"outcomes, found {agg.models.n_models}")
    return Analysis(aggregates=agg, result=corr.value)


def current_plan(root: str | Path, cfg: AppConfig) -> Plan | None:
    """What ``loopgap recompute`` would do now (None for a store without episodes); reads, never writes."""
    episodes = stored_episodes(Path(root))
    return store_plan(Path(root), episodes, cfg) if episodes.height else None


def recompute(
    root: str | Path,
    cfg: AppConfig,
    *,
    jobs: int = 1,
    dry_run: bool = False,
    force: bool | str = False,
    progress: ProgressFn | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> RecomputeReport:
    """Bring every derived table up to date: ``matches``, ``episode_metrics``, ``model_metrics``, ``correlations``.

    Args:
        root: Store root.
        cfg: The configuration.
        jobs: Worker processes for the per-episode stages; 0 means one per core.
        dry_run: Only plan.
        force: Rerun every stage (True) or the stage of that name, even if up to date.
        progress: Called as ``progress(done, total)`` after each episode.
        should_stop: Asked after the per-episode stages and after each store-wide stage; when it says True
            the run ends there (``RecomputeReport.stopped``), with everything finished so far recorded, so
            the next run goes on from there.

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
        note = outdated_message(Manifest(root))
        if dry_run and note:
            # An older store's tables do not read as this schema's (integer route ids before v3): what would
            # be computed is known only after the upgrade the run does first.
            empty = pl.DataFrame(schema=polars_schema("episodes"))
            return RecomputeReport(plan=store_plan(root, empty, cfg, force=force), dry_run=True, note=note)
        upgraded = 0 if dry_run else upgrade_store(root)
        episodes = stored_episodes(root)
        if episodes.is_empty():
            raise StoreError(root, "the store holds no episodes; run `loopgap ingest` first")
        if dry_run:
            return RecomputeReport(plan=store_plan(root, episodes, cfg, force=force), dry_run=True)
        the_plan = store_plan(root, episodes, cfg, force=force)
        report = RecomputeReport(plan=the_plan, upgraded=upgraded)
        heal_derived(root)
        for old in legacy_derived_paths(root):
            shutil.rmtree(old, ignore_errors=True)
        state = DerivedState(root)
        recorded = _recorded(root)
        present = _present(root)
        tasks = list(the_plan.tasks)
        # An episode's rows in a pack must go before it is written loose again: a loose part whose episode is a
        # member of its partition's pack is superseded (packs.live_files), and would not be read.
        for table, where in present.items():
            again = {t.episode_id for t in tasks if any(stage(n).output == table for n in t.stages)}
            packs.drop(root, table, (set(the_plan.removed) | again) & where.keys())
        for eid in the_plan.removed:
            for fps in recorded.values():
                fps.pop(eid, None)
        done = 0
        try:
            for t in _execute(str(root), tasks, cfg, jobs):
                for name, fp in t.fingerprints.items():
                    recorded[name][t.episode_id] = fp
                done += 1
                if progress:
                    progress(done, len(tasks))
        finally:
            # Also after a failure: what was written and recorded need not be computed again.
            for name, fps in recorded.items():
                state.write(name, fps)
        report.computed = done

        made: dict[str, Any] = {}
        for i, name in enumerate(the_plan.store_stages):
            if should_stop is not None and should_stop():
                report.stopped = the_plan.store_stages[i:]
                break
            st = stage(name)
            result = _run_store_stage(root, name, cfg, made)
            if result is not None:
                write_table(root, st.output, result.table, name=st.output)
                report.rows[st.output] = result.table.num_rows
            # After the output: a run killed in between finds the old map, and runs the stage again.
            state.write(name, {**the_plan.store_inputs[name], "output": "none" if result is None else "written"})
        report.skipped = tuple(s.name for s in STAGES if s.scope == "store" and s.name not in the_plan.store_stages)
        agg: stages.Aggregates | None = made.get(stage("aggregate").output)
        if agg is not None:
            report.models = agg.models.n_models
            report.excluded = len(agg.excluded)
            report.coverage = agg.coverage
            corr = made.get(stage("correlate").output)
            if corr is not None:
                report.analysis = Analysis(aggregates=agg, result=corr)
                report.correlations = report.rows["correlations"]
            elif "correlate" in the_plan.store_stages and "correlate" not in report.stopped:
                report.note = agg.coverage.lines(MIN_MODELS)[-1]
        report.packed = packs.compact(root)
        refresh_catalog(root)
    report.seconds = time.perf_counter() - t0
    return report


def _execute(root: str, tasks: list[Task], cfg: AppConfig, jobs: int) -> Iterator[Task]:
    """Run the tasks, here or on the executor of ``cfg.executor`` (worker processes, a Dask cluster), in batches
    in storage order; yields each task once its parts are written."""
    workers = jobs if jobs > 0 else (os.cpu_count() or 1)
    # In storage order, so that a batch's tasks read neighbouring rows of the same packs.
    pending = sorted(zip(tasks, _task_inputs(Path(root), tasks), strict=True), key=lambda ti: _storage_order(*ti))
    if not pending:
        return
    if not uses_cluster(cfg.executor) and (workers <= 1 or len(pending) <= 1):
        readers: dict[str, packs.Reader] = {}
        for t, inputs in pending:
            _run_task(root, t, cfg, inputs, readers)
            yield t
        return
    # The parent holds polars and DuckDB thread pools: process_pool never forks it (see loopgap._procs).
    with open_executor(cfg.executor, min(workers, len(pending)), preload=["loopgap.pipeline.runner"],
                       root=root) as pool:
        # Four batches per worker: long enough runs of one pack, short enough to balance the workers.
        size = max(1, -(-len(pending) // (4 * pool.slots)))
        batches = [pending[i:i + size] for i in range(0, len(pending), size)]
        futures = [(pool.executor.submit(_run_batch, root, batch, cfg), batch) for batch in batches]
        for fut, batch in futures:
            fut.result()
            yield from (t for t, _ in batch)
