"""The loopgap error tree.

One root, :class:`LoopgapError`, as in mcap's ``McapError``: the CLI catches it, prints its message on one
line and exits 1. Each layer has its own subclass, and each class builds its message from typed attributes so
that every message names the file, topic, frame or key that is wrong.
"""

from __future__ import annotations

from pathlib import Path


class LoopgapError(Exception):
    """Root of every error loopgap raises on purpose."""

    #: Process exit code the CLI uses for this error.
    exit_code: int = 1


# --- config -------------------------------------------------------------------------------------------------


class ConfigError(LoopgapError):
    """A bad ``loopgap.toml``: unknown key, wrong type or impossible value."""

    def __init__(self, key: str, problem: str, source: str | Path | None = None) -> None:
        self.key = key
        self.problem = problem
        self.source = str(source) if source is not None else None
        where = f"{self.source}: " if self.source else ""
        super().__init__(f"{where}config key '{key}': {problem}")


# --- logs (the episode-log contract) ------------------------------------------------------------------------


class LogFormatError(LoopgapError, ValueError):
    """Data handed to the episode writer, or found in a log, violates the contract."""

    def __init__(self, topic: str, frame_idx: int | None, field: str, problem: str) -> None:
        self.topic = topic
        self.frame_idx = frame_idx
        self.field = field
        self.problem = problem
        frame = f" frame {frame_idx}" if frame_idx is not None else ""
        super().__init__(f"{topic}{frame} field '{field}': {problem}")


class LogReadError(LoopgapError):
    """A log file cannot be read at all (not MCAP, truncated beyond salvage, corrupt)."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class LogValidationError(LoopgapError):
    """``loopgap validate`` found errors in one or more files (the per-file report says which)."""


# --- store, ingest and queries (owned by loopgap.store / loopgap.ingest / loopgap.queries) ------------------


class SchemaMismatchError(LoopgapError):
    """Rows handed to the store do not match the table's schema (or the table does not exist)."""

    def __init__(self, table: str, problem: str) -> None:
        self.table = table
        self.problem = problem
        super().__init__(f"table '{table}': {problem}")


class UnknownTableError(SchemaMismatchError, KeyError):
    """No table or view of that name; a :class:`KeyError` too, so ``except KeyError`` works as for a mapping."""

    def __init__(self, table: str, known: tuple[str, ...]) -> None:
        self.known = known
        super().__init__(table, f"unknown table (known: {', '.join(known)})")

    def __str__(self) -> str:
        # KeyError's own __str__ quotes its argument; the message is a sentence, shown as is.
        return str(self.args[0])


class StoreError(LoopgapError):
    """The store cannot be opened or written (missing root, locked catalog, bad layout)."""

    def __init__(self, root: str | Path, problem: str) -> None:
        self.root = str(root)
        self.problem = problem
        super().__init__(f"store {self.root}: {problem}")


class IngestError(LoopgapError):
    """One input file cannot be ingested; the batch quarantines it and goes on."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class CorruptLogError(IngestError):
    """An input file is damaged or does not follow its format (retrying cannot help)."""


class QueryError(LoopgapError):
    """A SQL query failed (syntax, unknown table or column); the message is DuckDB's first line."""

    def __init__(self, problem: str) -> None:
        self.problem = problem
        super().__init__(f"query failed: {problem}")


# --- executors (loopgap.executors: where ingest and the per-episode stages run) ------------------------------


class ExecutorError(LoopgapError):
    """The executor cannot run the work: a Dask scheduler out of reach, workers that cannot run loopgap or do
    not see the store, a task whose workers kept dying."""

    def __init__(self, where: str, problem: str) -> None:
        self.where = where
        self.problem = problem
        super().__init__(f"{where}: {problem}")


# --- sim (the closed-loop simulator) ------------------------------------------------------------------------


class SimError(LoopgapError):
    """A simulator request that cannot run: an unknown detector profile, an impossible route or planner."""

    def __init__(self, what: str, problem: str) -> None:
        self.what = what
        self.problem = problem
        super().__init__(f"simulate {what}: {problem}")
