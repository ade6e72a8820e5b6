"""Where things live under a store root.

::

    <root>/tables/<table>/model=<m>/<part>.parquet     base tables, one part per ingested file
    <root>/derived/<table>/[model=<m>/]<part>.parquet  derived tables (pipeline stages)
    <root>/manifest/<source_id>.json                   one entry per ingested (or quarantined) file
    <root>/.../model=<m>/pack-<digest>.parquet          a pack: many parts of one partition in one file
    <root>/manifest/derived/<stage>.json               fingerprints of a pipeline stage's parts, by episode
    <root>/manifest/packs/<table>.json                 which parts each of a table's packs holds
    <root>/catalog.duckdb                              a view per table, for any DuckDB client
    <root>/README.md                                   what the store holds and how to open it

Partition values are percent-encoded (``/`` and ``=`` cannot appear in a directory name), as Hive, pyarrow,
polars and DuckDB decode them. A partition column is stored in the directory names only, not in the files
(Hive's layout: what pandas, pyarrow, polars and DuckDB read by default); :func:`loopgap.store.io.read_part`
puts it back when one part is read on its own.
Temporary files start with ``.`` and end in ``.tmp``; no reader's glob matches them.

A root may hold any character, glob characters included (``st[ab]``), so a path handed to DuckDB, which
expands ``*``, ``?`` and ``[`` in every path it reads, goes through :func:`glob_escape` first.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from urllib.parse import quote, unquote

from loopgap.store.schemas import spec

MANIFEST_DIR = "manifest"
#: Under the manifest directory: the pipeline's fingerprints (not entries: the entry glob skips it).
DERIVED_STATE_DIR = "derived"
#: Under the manifest directory: the pack index of each table (:mod:`loopgap.store.packs`).
PACK_INDEX_DIR = "packs"
#: A pack's file name starts with this; a part's name is an id (hex), which never does.
PACK_PREFIX = "pack-"
#: What recompute kept before its state moved under the manifest (issue 12); removed by the next recompute.
LEGACY_DERIVED_STATE = ("_state", "_matches")
CATALOG_FILE = "catalog.duckdb"
CATALOG_STATE_FILE = ".catalog.json"
#: What the store holds and how to open it (:mod:`loopgap.store.readme`).
README_FILE = "README.md"
LOCK_FILE = ".lock"
TMP_SUFFIX = ".tmp"
#: DuckDB's glob characters, each replaced by a one-character class that matches only itself.
_GLOB_ESCAPES = {"[": "[[]", "*": "[*]", "?": "[?]"}
_GLOB_TABLE = str.maketrans(_GLOB_ESCAPES)


def temp_path(final: Path) -> Path:
    """The temporary name a file is written under before it is renamed to ``final`` (hidden, per process)."""
    return final.with_name(f".{final.name}.{os.getpid()}{TMP_SUFFIX}")


def table_dir(root: str | Path, table: str) -> Path:
    """The directory of a table."""
    s = spec(table)
    return Path(root) / ("tables" if s.kind == "base" else "derived") / table


def partition_dir(root: str | Path, table: str, partition: Mapping[str, str] | None = None) -> Path:
    """The directory of one partition: ``<table dir>/k=v/...`` in the table's ``partition_by`` order.

    Raises:
        SchemaMismatchError: Unknown table.
        ValueError: The partition keys are not the table's ``partition_by``.
    """
    s = spec(table)
    partition = dict(partition or {})
    if tuple(partition) != s.partition_by and set(partition) != set(s.partition_by):
        raise ValueError(f"table {table} is partitioned by {s.partition_by}, got {tuple(partition)}")
    d = table_dir(root, table)
    for key in s.partition_by:
        d = d / f"{key}={quote(str(partition[key]), safe='@+-_.,~ ')}"
    return d


def partition_values(path: str | Path, table: str) -> dict[str, str]:
    """The partition values a part's path holds: the inverse of :func:`partition_dir` (percent-decoded)."""
    keys = spec(table).partition_by
    out = {}
    for d in Path(path).parents[: len(keys)]:
        key, _, value = d.name.partition("=")
        if key in keys:
            out[key] = unquote(value)
    return out


def part_path(root: str | Path, table: str, name: str, partition: Mapping[str, str] | None = None) -> Path:
    """The file of one part (``name`` is usually an episode or source id)."""
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"bad part name {name!r}")
    return partition_dir(root, table, partition) / f"{name}.parquet"


def glob_escape(path: str | Path) -> str:
    """``path`` as a DuckDB glob that matches exactly that path (``st[ab]`` -> ``st[[]ab]``)."""
    # str.translate, not a join over characters: a Longest6 store's 5,762 paths took 0.27 s per connection.
    return str(path).translate(_GLOB_TABLE)


def table_glob(root: str | Path, table: str) -> str:
    """DuckDB glob matching every part of a table (absolute; the root escaped, so it is taken literally)."""
    depth = len(spec(table).partition_by)
    pattern = "/".join(["*"] * depth + ["*.parquet"])
    return glob_escape(Path(root).resolve() / table_dir("", table)) + "/" + pattern


def table_files(root: str | Path, table: str) -> list[Path]:
    """Every part of a table, sorted (as paths sort: by their parts).

    With ``os.scandir`` rather than ``Path.glob``, which for a Longest6 store's 5,762 parts cost 40 ms a
    listing (every query lists them).
    """
    dirs = [str(table_dir(root, table))]
    for _ in spec(table).partition_by:
        dirs = [e.path for d in dirs for e in _entries(d) if e.is_dir()]
    files = [e.path for d in dirs for e in _entries(d) if e.name.endswith(".parquet") and e.is_file()]
    return [Path(p) for p in sorted(files, key=lambda p: p.split("/"))]


def _entries(d: str) -> list[os.DirEntry[str]]:
    try:
        with os.scandir(d) as it:
            return list(it)
    except (FileNotFoundError, NotADirectoryError, PermissionError):  # as Path.glob: skipped
        return []


def manifest_dir(root: str | Path) -> Path:
    """The manifest directory."""
    return Path(root) / MANIFEST_DIR


def derived_state_path(root: str | Path, stage: str) -> Path:
    """The file holding one pipeline stage's fingerprints."""
    if not stage or "/" in stage or stage.startswith("."):
        raise ValueError(f"bad stage name {stage!r}")
    return manifest_dir(root) / DERIVED_STATE_DIR / f"{stage}.json"


def pack_index_path(root: str | Path, table: str) -> Path:
    """The file saying which parts each of a table's packs holds."""
    spec(table)
    return manifest_dir(root) / PACK_INDEX_DIR / f"{table}.json"


def is_pack(path: str | Path) -> bool:
    """Whether a table's file is a pack (else it is a part, named by its id)."""
    return Path(path).name.startswith(PACK_PREFIX)


def legacy_derived_paths(root: str | Path) -> list[Path]:
    """Private files of an older recompute (``derived/_state``, ``derived/_matches``) that are present."""
    return [p for p in (Path(root) / "derived" / name for name in LEGACY_DERIVED_STATE) if p.exists()]


def manifest_files(root: str | Path) -> list[Path]:
    """Every manifest entry file, sorted."""
    d = manifest_dir(root)
    return sorted(d.glob("*.json")) if d.is_dir() else []


def catalog_temporaries(root: str | Path) -> list[Path]:
    """Files a killed catalog refresh left: the catalog's and its state's temporary names, and DuckDB's WAL."""
    root = Path(root)
    out: list[Path] = []
    for name in (CATALOG_FILE, CATALOG_STATE_FILE):
        out += root.glob(f".{name}.*{TMP_SUFFIX}")
        out += root.glob(f".{name}.*{TMP_SUFFIX}.wal")
    return sorted(out)
