"""``loopgap status``'s view of a store: rows, manifest statuses, the recompute plan, coverage, the last runs.

Reads only (:func:`store_status` writes nothing); the plan is :mod:`loopgap.pipeline.runner`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import polars as pl

from loopgap.config import AppConfig
from loopgap.errors import StoreError
from loopgap.ingest.upgrade import outdated_message
from loopgap.pipeline import stages
from loopgap.pipeline.coverage import Coverage, coverage
from loopgap.pipeline.plan import Plan
from loopgap.pipeline.runner import store_plan, stored_episodes
from loopgap.store import Store, open_store, packs
from loopgap.store.runs import RunRecord, read_runs

__all__ = ["StoreStatus", "store_status"]


@dataclass(frozen=True)
class StoreStatus:
    """What is in a store and what is stale (``loopgap status``)."""

    root: Path
    rows: dict[str, int]
    files_by_status: dict[str, int]
    quarantined: tuple[tuple[str, str], ...]
    plan: Plan | None
    has_correlations: bool
    #: Why the store must be upgraded before its outcomes can be read (empty when it is current).
    upgrade: str = ""
    #: Per table, the packs and the loose parts its readers open (:func:`loopgap.store.packs.file_counts`).
    files: dict[str, tuple[int, int]] = field(default_factory=dict)
    #: How many episodes and models have offline metrics and outcomes now (None: no episode metrics of the
    #: current configuration, or the store must be upgraded first).
    coverage: Coverage | None = None
    runs: tuple[RunRecord, ...] = ()  #: The batch job's last runs, newest first (:mod:`loopgap.store.runs`).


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
    # An older store's tables read with the wrong types (integer route ids before schema 3): no plan, only the
    # line that says to upgrade it.
    upgrade = outdated_message(store.manifest())
    episodes = None if upgrade else stored_episodes(root)
    the_plan = store_plan(root, episodes, cfg) if episodes is not None and episodes.height else None
    rows = store.row_counts()
    return StoreStatus(root, rows, by_status, quarantined, the_plan, rows.get("correlations", 0) > 0,
                       upgrade, packs.file_counts(root),
                       None if episodes is None or not rows.get("episode_metrics") else _coverage(store, episodes, cfg),
                       tuple(read_runs(root, limit=5)))


def _coverage(store: Store, episodes: pl.DataFrame, cfg: AppConfig) -> Coverage | None:
    """What the store's episodes have now, by the aggregate stage's rule (:mod:`loopgap.pipeline.coverage`)."""
    chash = stages.config_hash(cfg.metrics)
    with_metrics = (store.table("episode_metrics").filter(pl.col("config_hash") == chash).select("episode_id")
                    .unique().collect()["episode_id"].to_list())
    if not with_metrics:
        return None
    return coverage(stages.roles_of(episodes, store.table("outcomes").collect()), with_metrics)
