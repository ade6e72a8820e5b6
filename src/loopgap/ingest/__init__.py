"""MCAP episode logs and CARLA leaderboard results into the Parquet store.

:func:`ingest_paths` is the entry point (``loopgap ingest``); :func:`convert` turns one log's bytes into
rows of every base table without touching the store. A run is split in three: :mod:`~loopgap.ingest.plan`
(what to ingest), :mod:`~loopgap.ingest.workers` (the per-file work, in processes) and
:mod:`~loopgap.ingest.commit` (the parent's atomic commit); :mod:`~loopgap.ingest.run` orders them.
"""

from loopgap.ingest.episode import EpisodeTables, convert
from loopgap.ingest.outcome import FileOutcome, IngestReport
from loopgap.ingest.plan import walk
from loopgap.ingest.run import ingest_paths
from loopgap.store.heal import heal

__all__ = ["EpisodeTables", "FileOutcome", "IngestReport", "convert", "heal", "ingest_paths", "walk"]
