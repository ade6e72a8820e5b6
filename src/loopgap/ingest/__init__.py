"""MCAP episode logs and CARLA leaderboard results into the Parquet store.

:func:`ingest_paths` is the entry point (``loopgap ingest``); :func:`convert` turns one log's bytes into
rows of every base table without touching the store.
"""

from loopgap.ingest.episode import EpisodeTables, convert
from loopgap.ingest.run import FileOutcome, IngestReport, heal, ingest_paths, walk

__all__ = ["EpisodeTables", "FileOutcome", "IngestReport", "convert", "heal", "ingest_paths", "walk"]
