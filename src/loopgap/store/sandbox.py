"""The SQL sandbox: every query over a store runs here (``loopgap query``, :meth:`Store.sql`, :meth:`Store.connect`).

A store is shared, and its SQL users are not trusted with it (docs/security.md). DuckDB can read and write any
file, attach databases, load extensions and change its own limits, so each query gets a fresh in-memory
DuckDB that is closed off with DuckDB's own settings before the user's SQL reaches it:

* ``enable_external_access = false`` with ``allowed_directories`` = the store's ``tables/``, ``derived/``
  and ``manifest/`` folders: nothing else can be read (``read_csv('/etc/passwd')``, ``glob('/**')``),
  attached, exported, or written outside them;
* ``lock_configuration = true`` after ``memory_limit``, ``threads`` and ``temp_directory = ''`` (no
  spilling, so nothing is written to disk), extension auto-install and auto-load off, replacement scans of
  Python variables off: ``SET`` and ``PRAGMA`` cannot undo any of it;
* exactly one statement, checked with DuckDB's own parser (``extract_statements``), and only a read
  (``SELECT``, which DuckDB also reports for ``WITH``, ``FROM``, ``VALUES``, ``DESCRIBE``, ``SHOW`` and
  ``SUMMARIZE``). DuckDB lets ``COPY ... TO`` overwrite an allowed file, so this check is what keeps the
  store's own files safe; ``EXPLAIN`` is refused too, as ``EXPLAIN ANALYZE`` executes what it explains;
* a timeout (``con.interrupt()`` from a timer thread) and a cap on the result's size (the memory limit).

The views are the catalog's (:func:`~loopgap.store.catalog.create_views`) over the files present, so the
query never reads or writes ``catalog.duckdb`` and works on a moved or read-only store.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from types import TracebackType

import duckdb
import orjson
import pyarrow as pa

from loopgap.config import QueryConfig
from loopgap.errors import QueryError
from loopgap.store.catalog import Source, create_views
from loopgap.store.layout import glob_escape, manifest_dir, manifest_files
from loopgap.store.manifest import Manifest, outdated_message
from loopgap.store.packs import live_files
from loopgap.store.schemas import TABLES
from loopgap.store.views import VIEWS

#: Statement types a query may have. DuckDB parses DESCRIBE, SHOW, SUMMARIZE, FROM-first, VALUES and
#: UNPIVOT as SELECT; PIVOT is a MULTI statement (it creates a type first) and is refused with the rest.
ALLOWED_STATEMENTS = frozenset({duckdb.StatementType.SELECT})
#: A table whose parts hold at most this many bytes is read into memory when a query first names it
#: (:meth:`SandboxedConnection._cache_if_small`): episodes, outcomes, events and the per-model tables.
CACHE_MAX_BYTES = 16 << 20
#: Rows per Arrow batch while a result is collected (its size is checked after each batch).
_BATCH_ROWS = 1 << 16


def check_statement(query: str) -> None:
    """Refuse anything but exactly one read-only statement.

    Raises:
        QueryError: Empty, unparseable, more than one statement, or not a read (the type is named).
    """
    try:
        statements = duckdb.extract_statements(query)
    except duckdb.Error as exc:
        raise QueryError(first_line(exc)) from None
    if not statements:
        raise QueryError("empty query")
    if len(statements) > 1:
        kinds = ", ".join(s.type.name for s in statements)
        raise QueryError(f"refused: {len(statements)} statements ({kinds}); a query is exactly one statement")
    kind = statements[0].type
    if kind not in ALLOWED_STATEMENTS:
        raise QueryError(f"refused: {kind.name} statement; queries are read-only (one SELECT, WITH, FROM, "
                         "DESCRIBE, SHOW or SUMMARIZE; docs/security.md)")


def first_line(exc: BaseException) -> str:
    """An exception's message, first line only (DuckDB adds hints and context on later lines)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _cgroup_memory_bytes() -> int | None:
    """This process's cgroup memory limit (v2, else v1), if any."""
    candidates = [Path("/sys/fs/cgroup/memory.max"), Path("/sys/fs/cgroup/memory/memory.limit_in_bytes")]
    try:
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            _, controllers, rel = line.split(":", 2)
            if controllers == "":
                candidates.insert(0, Path("/sys/fs/cgroup") / rel.lstrip("/") / "memory.max")
    except (OSError, ValueError):
        pass
    limits = []
    for path in candidates:
        try:
            text = path.read_text().strip()
        except OSError:
            continue
        if text.isdigit():
            limits.append(int(text))
    return min(limits) if limits else None


def memory_limit(cfg: QueryConfig) -> str:
    """The effective memory cap: the configured one, else half of what this process may use.

    DuckDB's own default is 80 % of the machine's RAM as the kernel reports it, which ignores a container's
    limit and leaves nothing for a second user of the machine.
    """
    if cfg.memory_limit:
        return cfg.memory_limit
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    cgroup = _cgroup_memory_bytes()
    if cgroup is not None:
        total = min(total, cgroup)
    return f"{max(total // 2, 1 << 28) >> 20}MiB"


def threads(cfg: QueryConfig) -> int:
    """The effective thread count: the configured one, else the cores this process may run on."""
    if cfg.threads:
        return cfg.threads
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _size_bytes(con: duckdb.DuckDBPyConnection) -> int:
    row = con.execute("SELECT current_setting('memory_limit')").fetchall()[0]
    text = str(row[0]) if row else ""
    number, _, unit = text.partition(" ")
    scale = {"bytes": 1, "KiB": 1 << 10, "MiB": 1 << 20, "GiB": 1 << 30, "TiB": 1 << 40,
             "KB": 10**3, "MB": 10**6, "GB": 10**9, "TB": 10**12}
    try:
        return int(float(number) * scale[unit])
    except (KeyError, ValueError):
        return 1 << 62


def _refs(node: object, names: set[str], functions: set[str]) -> None:
    """Table names and table functions anywhere in a ``json_serialize_sql`` tree."""
    if isinstance(node, dict):
        kind = node.get("type")
        if kind == "BASE_TABLE" and node.get("schema_name") in ("", "main", None):
            names.add(str(node.get("table_name")))
        elif kind == "TABLE_FUNCTION":
            functions.add(str(node.get("function", {}).get("function_name")))
        for value in node.values():
            _refs(value, names, functions)
    elif isinstance(node, list):
        for value in node:
            _refs(value, names, functions)


class SandboxedConnection:
    """A DuckDB connection over one store's tables, closed off as the module docstring says.

    It offers :meth:`sql` only (results as Arrow); the DuckDB connection itself is not handed out, because
    its API runs anything without the statement check. Views see the parts present when it opened.

    Args:
        root: Store root.
        cfg: Limits (timeout, memory, threads).
        cache_small: Read small tables into memory when first named (for a connection kept across queries).

    Raises:
        QueryError: DuckDB refused to open the store's files.
    """

    def __init__(self, root: str | Path, cfg: QueryConfig | None = None, *, cache_small: bool = False) -> None:
        self.root = Path(root)
        self.cfg = cfg or QueryConfig()
        self._cache_small = cache_small
        root_abs = self.root.resolve()
        sources: dict[str, Source] = {}
        self._paths: dict[str, list[Path]] = {}
        for name, files in [*((t, live_files(root_abs, t)) for t in TABLES), ("manifest", manifest_files(root_abs))]:
            sources[name] = [glob_escape(p) for p in files] or None
            self._paths[name] = files
        # The store's three folders, not its thousands of files: DuckDB checks every path it opens against
        # the list, and setting a list of 5,762 paths (a Longest6 store) took 0.12 s per connection. Nothing
        # outside them can be read; inside, there is nothing but the store's own files. DuckDB checks the
        # path as written and, for a glob, each file it expands to: an escaped name (``st[[]ab]``) and the
        # file it names (``st[ab]``) must both be allowed.
        folders = [root_abs / "tables", root_abs / "derived", manifest_dir(root_abs)]
        allowed = sorted({f"{form}/" for d in folders for form in (str(d), glob_escape(d))})
        self._sources = sources
        self._bound: set[str] = set()
        self._con = duckdb.connect(":memory:")
        self._lock = threading.Lock()
        self._running = False
        try:
            for setting, value in (("memory_limit", memory_limit(self.cfg)), ("threads", threads(self.cfg)),
                                   ("temp_directory", ""), ("autoinstall_known_extensions", False),
                                   ("autoload_known_extensions", False), ("python_enable_replacements", False),
                                   ("parquet_metadata_cache", True),
                                   ("allowed_directories", allowed), ("enable_external_access", False)):
                self._con.execute(f"SET {setting} = $v", {"v": value})
            # Typed empty views now, real ones when a query names them (:meth:`_bind`): DuckDB binds a view,
            # reading every part's footer, when it is created, which for all tables costs more than most queries.
            create_views(self._con, {})
            self._con.execute("SET lock_configuration = true")
            self._max_bytes = _size_bytes(self._con)
        except duckdb.Error as exc:
            self._con.close()
            raise QueryError(f"cannot open the store's tables: {first_line(exc)}") from None

    def sql(self, query: str, params: dict[str, object] | None = None, *,
            timeout_s: float | None = None) -> pa.Table:
        """Run one read-only statement.

        Args:
            query: One SQL statement over the views (:data:`~loopgap.store.schemas.TABLES`, ``manifest``).
            params: DuckDB named parameters (``$name`` in the query).
            timeout_s: Overrides the configured timeout for this call.

        Returns:
            The result as an Arrow table.

        Raises:
            QueryError: Refused, failed, timed out, out of memory, or a result larger than the memory limit.
        """
        try:
            return self._sql(query, params, timeout_s)
        except QueryError as exc:
            # A store of an older schema version fails in DuckDB's words (a column not found); say why.
            # ... or reads a column of another type (integer route ids before schema 3) as this schema's.
            older = ("Binder Error", "Conversion Error", "Mismatch Type Error")
            stale = outdated_message(Manifest(self.root)) if any(k in exc.problem for k in older) else ""
            if stale:
                raise QueryError(f"{exc.problem}; {stale}") from None
            raise

    def _sql(self, query: str, params: dict[str, object] | None, timeout_s: float | None) -> pa.Table:
        check_statement(query)
        timeout = timeout_s if timeout_s is not None else self.cfg.timeout_s
        if not 0 < timeout < float("inf"):
            raise QueryError(f"timeout must be a positive number of seconds, got {timeout}")
        try:
            self._bind(query)
        except duckdb.Error as exc:
            raise QueryError(f"cannot open the store's tables: {first_line(exc)}") from None
        timer = threading.Timer(timeout, self._interrupt)
        timer.daemon = True
        with self._lock:
            self._running = True
        timer.start()
        try:
            rel = self._con.sql(query, params=params) if params else self._con.sql(query)
            if rel is None:
                return pa.table({})
            reader = rel.to_arrow_reader(_BATCH_ROWS)
            batches, size = [], 0
            for batch in reader:
                size += batch.nbytes
                if size > self._max_bytes:
                    raise QueryError(f"result larger than the memory limit ({memory_limit(self.cfg)}, [query] "
                                     "memory_limit); aggregate or add a LIMIT")
                batches.append(batch)
            return pa.Table.from_batches(batches, schema=reader.schema)
        except duckdb.InterruptException:
            raise QueryError(f"timed out after {timeout:g} s (loopgap query --timeout, [query] timeout_s)") from None
        except duckdb.OutOfMemoryException as exc:
            raise QueryError(f"out of memory ({memory_limit(self.cfg)}, [query] memory_limit): "
                             f"{first_line(exc)}") from None
        except duckdb.PermissionException as exc:
            raise QueryError(f"refused: {first_line(exc)} (a query reads the store's tables only)") from None
        except duckdb.Error as exc:
            raise QueryError(first_line(exc)) from None
        finally:
            timer.cancel()
            with self._lock:
                self._running = False

    def _bind(self, query: str) -> None:
        """Give every table ``query`` reads its real view (DuckDB's parse tree names them)."""
        pending = set(self._sources) - self._bound
        if not pending:
            return
        row = self._con.execute("SELECT json_serialize_sql($q)", {"q": query}).fetchall()[0]
        tree = orjson.loads(row[0])
        names: set[str] = set()
        functions: set[str] = set()
        _refs(tree, names, functions)
        # A table function may run SQL given as a string (query, query_table), whose tables the tree does
        # not show: then every table gets its view.
        named = names | {t for v in names & VIEWS.keys() for t in VIEWS[v].reads}
        wanted = pending if tree.get("error") or functions else pending & named
        if wanted:
            create_views(self._con, {name: self._sources[name] for name in wanted}, only=wanted)
            self._bound |= wanted
            if self._cache_small:
                for name in sorted(wanted & TABLES.keys()):
                    self._cache_if_small(name)

    def _cache_if_small(self, name: str) -> None:
        """Read a small table into memory once, so later queries on this connection do not reopen its files.

        A store holds one part per episode, so a 576-row ``outcomes`` is 576 files, and reading them costs
        about 0.17 ms each, every query (25 of the 38 ms of ``from outcome`` on the demo store). The copy
        lives in this connection's own in-memory database (schema ``_cache``, out of ``SHOW TABLES``), so
        it is as current as the view's file list, which is fixed when the connection opens. Only for a
        connection that runs many queries (:meth:`Store.sql`'s): copying every column costs more than one
        query that reads a few.
        """
        files = self._paths.get(name) or []
        try:
            size = sum(p.stat().st_size for p in files)
        except OSError:
            return
        if not files or size > CACHE_MAX_BYTES:
            return
        self._con.execute("CREATE SCHEMA IF NOT EXISTS _cache")
        self._con.execute(f'CREATE OR REPLACE TABLE _cache."{name}" AS SELECT * FROM "{name}"')
        self._con.execute(f'CREATE OR REPLACE VIEW "{name}" AS SELECT * FROM _cache."{name}"')

    def _interrupt(self) -> None:
        # Under the lock, so that a timer firing as its query ends cannot interrupt the next one.
        with self._lock:
            if self._running:
                self._con.interrupt()

    def close(self) -> None:
        """Close the connection."""
        self._con.close()

    def __enter__(self) -> SandboxedConnection:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
