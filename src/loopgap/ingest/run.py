"""``ingest_paths``: walk, convert in parallel processes, commit atomically, report.

Order of a run, each step safe to interrupt with ``kill -9``:

1. Take ``<root>/.lock`` (one writer at a time) and :func:`~loopgap.store.heal.heal` what a killed run left:
   temporary files, parts without a manifest entry (a run killed between its renames and its manifest
   write), and the old episode of a ``--replace`` that did not finish; then upgrade what an older schema
   version wrote (:mod:`loopgap.ingest.upgrade`).
2. Walk the paths for ``*.mcap`` and ``*.json`` and sort the files against the manifest
   (:mod:`loopgap.ingest.plan`): a directory that cannot be listed, or an entry that is not a regular file, is
   reported; a file whose path, size and mtime match a manifest entry is skipped without being read. Files of
   equal size are hashed in the parent: of several with one content, only the first in path order goes on,
   the others are reported as its duplicates.
3. Workers (:mod:`loopgap.ingest.workers`) hash each log (SHA-256 of its bytes = ``episode_id``; a content
   already stored is skipped), convert it and write its parts under temporary names (nothing visible yet).
   A file removed since the walk is reported as vanished; the batch goes on.
4. The parent commits results in path order (:mod:`loopgap.ingest.commit`): identity check, parts renamed
   into place (``episodes`` last), then the manifest entry. A file that fails anywhere is quarantined: its
   manifest entry records the reason and the batch goes on. Leaderboard files come last, so that their
   records can match the episodes of the same run.
5. Refresh ``catalog.duckdb``.
"""

from __future__ import annotations

import time
from pathlib import Path

from loopgap.config import ExecutorConfig, IngestConfig
from loopgap.ingest.commit import Committer
from loopgap.ingest.outcome import FileOutcome, IngestReport, ProgressFn, duplicate
from loopgap.ingest.plan import bytes_id, copies, log_id, sort_inputs, walk
from loopgap.ingest.upgrade import upgrade_store
from loopgap.ingest.workers import run_workers
from loopgap.store.heal import heal
from loopgap.store.lock import store_lock
from loopgap.store.manifest import Manifest


def ingest_paths(
    paths: list[str | Path],
    root: str | Path,
    *,
    jobs: int = 1,
    replace: bool = False,
    model: str | None = None,
    adapter_topics: dict[str, str] | None = None,
    limits: IngestConfig | None = None,
    progress: ProgressFn | None = None,
    wait: bool = False,
    executor: ExecutorConfig | None = None,
) -> IngestReport:
    """Ingest MCAP episode logs and CARLA leaderboard results into a store.

    Args:
        paths: Files or directories (searched recursively for ``*.mcap`` and ``*.json``).
        root: Store root (created if missing).
        jobs: Worker processes; 0 means one per core.
        replace: Replace a stored episode whose identity (model, route, repetition) arrives with new content.
        model: Model of leaderboard results files (default: each file's directory name).
        adapter_topics: ``[ingest] adapter_topics``.
        limits: ``[ingest]`` settings bounding a chunk's declared size (defaults when None).
        progress: Called after each file as ``progress(done, total, outcome)``.
        wait: Wait for another process holding the store's lock instead of failing.
        executor: ``[executor]``: where the logs are converted (None: worker processes here, ``jobs`` of them);
            the commit, in path order, is always this process's.

    Returns:
        What happened to every file.

    Raises:
        StoreError: Another process holds the store's lock (and ``wait`` is False).
        ExecutorError: A Dask executor that cannot run the work (scheduler out of reach, workers that do not
            see the store).
    """
    t0 = time.perf_counter()
    root = Path(root)
    found = walk(paths)
    outcomes: list[FileOutcome] = []
    total = len(found.files) + len(found.refused)
    bytes_read = 0
    with store_lock(root, wait=wait):
        healed = heal(root)
        manifest = Manifest(root)
        upgraded = upgrade_store(root, manifest)
        committer = Committer(root, manifest, replace)
        committer.changed = healed > 0 or upgraded > 0

        def done(outcome: FileOutcome) -> FileOutcome:
            outcomes.append(outcome)
            if progress is not None:
                progress(len(outcomes), total, outcome)
            return outcome

        inputs = sort_inputs(found, manifest.by_path())
        for outcome in inputs.settled:
            done(outcome)
        logs = inputs.logs
        # Copies never reach the workers: the first (in path order) is ingested and the others are reported
        # as its duplicates. Should that first file vanish before it is read, its copies are tried in the
        # next round.
        while logs:
            same = copies(logs, inputs.sizes, log_id)
            known = frozenset(e.source_id for e in manifest.entries.values() if e.status != "quarantined")
            result: dict[str, FileOutcome] = {}
            for work in run_workers([f for f in logs if f not in same], root, known, dict(adapter_topics or {}),
                                    jobs, limits, executor):
                if not work.skipped:
                    bytes_read += work.size
                result[work.path] = done(committer.commit_episode(work))
            logs = [f for f, first in same.items() if result[str(first)].action == "vanished"]
            for f, first in same.items():
                if f not in logs:
                    done(duplicate(f, result[str(first)]))
        # Leaderboard files come after the logs of the same run, so that their records can match them.
        same = copies(inputs.boards, inputs.sizes, bytes_id)
        result = {}
        for f in inputs.boards:
            if f in same and result[str(same[f])].action != "vanished":
                done(duplicate(f, result[str(same[f])]))
                continue
            outcome, n = committer.commit_leaderboard(f, model)
            bytes_read += n
            result[str(f)] = done(outcome)
        from loopgap.store.catalog import catalog_is_current, refresh_catalog  # DuckDB only in the parent

        if committer.changed or not catalog_is_current(root):
            refresh_catalog(root)
    return IngestReport(tuple(outcomes), tuple(found.empty), time.perf_counter() - t0,
                        bytes_read, str(root), healed, tuple(found.unreadable))
