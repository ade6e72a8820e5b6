"""Named queries: ``queries/sql/<name>.sql`` files with a header, run with typed parameters in the sandbox.

A named query is one read-only SQL statement whose header, a block of ``--`` lines at the top, says what it
is and what it takes::

    -- name: worst_routes
    -- description: The n routes of lowest driving score of each model.
    -- param: n INTEGER = 5  routes per model
    -- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
    SELECT ... WHERE $model IS NULL OR model = $model ... LIMIT $n

* ``name`` is the file's stem; ``description`` is one line; each ``param`` is
  ``NAME TYPE [= DEFAULT] [IN (VALUE, ...)] DOC``, with TYPE one of :data:`TYPES`, DEFAULT and the values SQL
  literals (``NULL``, ``'text'``, ``5``, ``0.5``, ``true``); a param without a default is required, one with
  ``IN (...)`` takes only those values. Other comment lines in the header are free text, but a
  ``-- lowercase_word:`` line is taken as a key, so a misspelt key is an error rather than a silent comment.
* The body uses DuckDB named parameters (``$n``) and is never built from strings: values reach DuckDB as
  bound parameters, so a value cannot change the statement.
* The header is checked when the file is parsed: an unknown key, a second ``name`` or ``description``, a
  parameter declared twice, declared but not used, or used but not declared is a :class:`NamedQueryError`
  naming the file.

:func:`parse_query` and :func:`bind` are pure; :func:`catalog` reads the package's files once;
:func:`run_named` runs a query exactly as ad-hoc SQL runs (:meth:`loopgap.store.Store.sql`, the sandbox of
:mod:`loopgap.store.sandbox`). docs/queries.md lists the queries shipped.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Final

from loopgap.config import QueryConfig
from loopgap.errors import LoopgapError

if TYPE_CHECKING:
    import pyarrow as pa

    from loopgap.store.api import Store

__all__ = [
    "DOC_BEGIN", "DOC_END", "TYPES", "NamedQuery", "NamedQueryError", "Param", "ParamError", "UnknownQueryError",
    "bind", "catalog", "catalog_markdown", "convert", "get_query", "parse_query", "run_named", "splice_markdown",
    "sql_parameters",
]

#: Parameter types a header may declare, and the Python values they accept.
TYPES: Final = ("VARCHAR", "INTEGER", "BIGINT", "DOUBLE", "BOOLEAN")
_INT_RANGE: Final = {"INTEGER": (-(2**31), 2**31 - 1), "BIGINT": (-(2**63), 2**63 - 1)}
_TRUE: Final = frozenset({"true", "t", "yes", "y", "1", "on"})
_FALSE: Final = frozenset({"false", "f", "no", "n", "0", "off"})

_KEY_RE = re.compile(r"^--\s*([a-z_]+):\s*(.*?)\s*$")
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_PARAM_RE = re.compile(
    r"^(?P<name>[A-Za-z_]\w*)\s+(?P<type>[A-Za-z]+)"
    r"(?:\s*=\s*(?P<default>'(?:[^']|'')*'|[^\s']+))?"
    r"(?:\s+IN\s*\((?P<choices>(?:'(?:[^']|'')*'|[^)'])*)\))?"
    r"(?:\s+(?P<doc>\S.*))?$")
_LIST_ITEM_RE = re.compile(r"\s*('(?:[^']|'')*'|[^,\s]+)\s*(?:,|$)")
_IDENT_RE = re.compile(r"[A-Za-z_]\w*")


class NamedQueryError(LoopgapError):
    """A named-query file whose header or body is malformed (a bug in the file, not in the call)."""

    def __init__(self, source: str, problem: str) -> None:
        self.source = source
        self.problem = problem
        super().__init__(f"{source}: {problem}")


class ParamError(LoopgapError, ValueError):
    """A call that does not fit a named query: unknown, missing or badly typed parameter (a usage error)."""

    exit_code = 2

    def __init__(self, query: str, problem: str) -> None:
        self.query = query
        self.problem = problem
        super().__init__(f"query {query}: {problem}")


class UnknownQueryError(LoopgapError, KeyError):
    """No named query of that name; the message lists the known ones (a usage error)."""

    exit_code = 2

    def __init__(self, name: str, known: tuple[str, ...]) -> None:
        self.name = name
        self.known = known
        super().__init__(name)

    def __str__(self) -> str:
        return f"unknown named query {self.name!r} (known: {', '.join(self.known) or 'none'})"


@dataclass(frozen=True, kw_only=True)
class Param:
    """One declared parameter of a named query.

    Attributes:
        name: As written after ``$`` in the body.
        type: One of :data:`TYPES`.
        default: The value used when the call does not give one (None: SQL NULL).
        required: No default was declared; the call must give a value.
        doc: What the parameter means.
        choices: The only values allowed (``IN (...)`` in the header); empty: any value of the type.
    """

    name: str
    type: str
    default: object
    required: bool
    doc: str
    choices: tuple[object, ...] = ()

    @staticmethod
    def show(value: object) -> str:
        """A value as the SQL literal a header writes (``NULL``, ``'text'``, ``5``, ``true``)."""
        return _show(value)

    @property
    def signature(self) -> str:
        """``name TYPE`` plus `` = default`` when it has one: how ``--list`` and the docs show it."""
        text = f"{self.name} {self.type}" + ("" if self.required else f" = {_show(self.default)}")
        return text + (f" IN ({', '.join(_show(c) for c in self.choices)})" if self.choices else "")


@dataclass(frozen=True, kw_only=True)
class NamedQuery:
    """A parsed named-query file.

    Attributes:
        name: The file's stem.
        description: One line.
        params: Declared parameters, in header order.
        sql: The whole file (header comments included: DuckDB ignores them).
        source: Where it was read from, for messages.
    """

    name: str
    description: str
    params: tuple[Param, ...]
    sql: str
    source: str


def _show(value: object) -> str:
    """A default as a SQL literal."""
    if value is None:
        return "NULL"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return "'" + value.replace("'", "''") + "'"
    return repr(value)


def _strip_literals(sql: str) -> str:
    """``sql`` with comments, string literals and quoted identifiers blanked (so ``'$x'`` is no parameter).

    Raises:
        ValueError: An unterminated string, quoted identifier or block comment.
    """
    out: list[str] = []
    i, n = 0, len(sql)
    while i < n:
        c = sql[i]
        if sql.startswith("--", i):
            j = sql.find("\n", i)
            i = n if j < 0 else j
        elif sql.startswith("/*", i):
            j = sql.find("*/", i + 2)
            if j < 0:
                raise ValueError("unterminated /* comment")
            i = j + 2
        elif c in "'\"":
            j = i + 1
            while True:
                j = sql.find(c, j)
                if j < 0:
                    raise ValueError(f"unterminated {c} quote")
                if sql.startswith(c * 2, j):  # a doubled quote is the quote itself
                    j += 2
                    continue
                break
            i = j + 1
        else:
            out.append(c)
            i += 1
            continue
        out.append(" ")
    return "".join(out)


def sql_parameters(sql: str) -> set[str]:
    """The named parameters (``$name``) a statement uses, outside comments and quotes.

    Raises:
        ValueError: Unterminated quote or comment, or a positional (``$1``) or dollar-quoted (``$$``) use.
    """
    text = _strip_literals(sql)
    names: set[str] = set()
    for m in re.finditer(r"\$", text):
        rest = text[m.end():]
        ident = _IDENT_RE.match(rest)
        if ident is None:
            raise ValueError(f"'${rest[:1]}' is not a named parameter ($name); positional and dollar-quoted "
                             "forms are not supported")
        names.add(ident.group())
    return names


def _literal(text: str, type_: str) -> object:
    """A header default, written as a SQL literal, as a Python value of ``type_``.

    Raises:
        ValueError: Not a literal of that type.
    """
    if text.upper() == "NULL":
        return None
    if type_ == "VARCHAR":
        if not (len(text) >= 2 and text[0] == text[-1] == "'"):
            raise ValueError(f"default {text} of a VARCHAR must be quoted ('...') or NULL")
        return text[1:-1].replace("''", "'")
    return convert(text, type_)


def convert(value: object, type_: str) -> object:
    """A parameter value as the Python value DuckDB binds for ``type_``.

    Strings (from ``-p key=value``) are parsed; other values must already be of the type (an int is accepted
    for DOUBLE). None is SQL NULL.

    Raises:
        ValueError: The value is not of the type (the message says what was expected).
    """
    if value is None:
        return None
    if type_ == "VARCHAR":
        if not isinstance(value, str):
            raise ValueError(f"expected VARCHAR (text), got {value!r}")
        return value
    if type_ == "BOOLEAN":
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
            return value.strip().lower() in _TRUE
        raise ValueError(f"expected BOOLEAN (true or false), got {value!r}")
    if type_ in _INT_RANGE:
        number: int | float
        if isinstance(value, int) and not isinstance(value, bool):
            number = value
        elif isinstance(value, str) and re.fullmatch(r"\s*[+-]?\d+\s*", value):
            number = int(value)
        else:
            raise ValueError(f"expected {type_} (a whole number), got {value!r}")
        lo, hi = _INT_RANGE[type_]
        if not lo <= number <= hi:
            raise ValueError(f"expected {type_}, got {number}, out of its range [{lo}, {hi}]")
        return number
    if type_ == "DOUBLE":
        if isinstance(value, bool):
            raise ValueError(f"expected DOUBLE (a number), got {value!r}")
        try:
            number = float(value) if isinstance(value, int | float | str) else math.nan
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            raise ValueError(f"expected DOUBLE (a finite number), got {value!r}")
        return number
    raise ValueError(f"unknown type {type_} (known: {', '.join(TYPES)})")


def _parse_param(text: str) -> Param:
    m = _PARAM_RE.match(text)
    if m is None:
        raise ValueError(f"param {text!r}: expected 'NAME TYPE [= DEFAULT] DESCRIPTION'")
    name, type_, default, doc = m["name"], m["type"].upper(), m["default"], (m["doc"] or "").strip()
    if type_ not in TYPES:
        raise ValueError(f"param {name}: unknown type {m['type']} (known: {', '.join(TYPES)})")
    if not doc:
        raise ValueError(f"param {name}: no description after its type and default")
    try:
        value = None if default is None else _literal(default, type_)
        choices = () if m["choices"] is None else tuple(_literal(t, type_) for t in _list_items(m["choices"]))
    except ValueError as exc:
        raise ValueError(f"param {name}: {exc}") from None
    if m["choices"] is not None and not choices:
        raise ValueError(f"param {name}: IN () lists no value")
    if choices and value is not None and value not in choices:
        raise ValueError(f"param {name}: default {_show(value)} is not one of its IN (...) values")
    return Param(name=name, type=type_, default=value, required=default is None, doc=doc, choices=choices)


def _list_items(text: str) -> list[str]:
    """The literals of an ``IN (a, 'b', ...)`` list (without the parentheses).

    Raises:
        ValueError: Not a comma-separated list of literals.
    """
    items, pos = [], 0
    text = text.strip()
    while pos < len(text):
        m = _LIST_ITEM_RE.match(text, pos)
        if m is None or m.end() == pos:
            raise ValueError(f"IN ({text}): expected a comma-separated list of literals")
        items.append(m.group(1))
        pos = m.end()
    return items


def parse_query(text: str, source: str) -> NamedQuery:
    """Parse and check one named-query file.

    Args:
        text: The file's contents.
        source: Its path, as messages should name it; its stem must equal the header's ``name``.

    Returns:
        The query.

    Raises:
        NamedQueryError: The header or body is malformed (the message names ``source`` and the problem).
    """
    fields: dict[str, str] = {}
    params: list[Param] = []
    body_start = None
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        if not line.startswith("--"):
            body_start = lineno
            break
        m = _KEY_RE.match(line)
        if m is None:
            continue  # a free comment line inside the header
        key, value = m.groups()
        if key == "param":
            try:
                param = _parse_param(value)
            except ValueError as exc:
                raise NamedQueryError(source, f"line {lineno}: {exc}") from None
            if any(p.name == param.name for p in params):
                raise NamedQueryError(source, f"line {lineno}: param {param.name} declared twice")
            params.append(param)
        elif key in ("name", "description"):
            if key in fields:
                raise NamedQueryError(source, f"line {lineno}: a second '{key}:' line")
            fields[key] = value
        else:
            raise NamedQueryError(source, f"line {lineno}: unknown header key '{key}' "
                                          "(known: name, description, param)")
    stem = Path(source).stem
    name = fields.get("name")
    if not name:
        raise NamedQueryError(source, "no '-- name:' line in the header")
    if not _NAME_RE.match(name):
        raise NamedQueryError(source, f"name {name!r} must be lower_snake_case")
    if name != stem:
        raise NamedQueryError(source, f"name {name!r} differs from the file's name {stem!r}")
    if not fields.get("description"):
        raise NamedQueryError(source, "no '-- description:' line in the header")
    if body_start is None:
        raise NamedQueryError(source, "no SQL after the header")
    try:
        used = sql_parameters(text)
    except ValueError as exc:
        raise NamedQueryError(source, str(exc)) from None
    declared = {p.name for p in params}
    if undeclared := sorted(used - declared):
        raise NamedQueryError(source, "uses $" + ", $".join(undeclared) + " but the header declares no such "
                              "param (add '-- param: NAME TYPE [= DEFAULT] DESCRIPTION')")
    if unused := sorted(declared - used):
        raise NamedQueryError(source, f"declares param {', '.join(unused)} but the SQL never uses it")
    return NamedQuery(name=name, description=fields["description"], params=tuple(params), sql=text,
                      source=source)


def bind(query: NamedQuery, given: Mapping[str, object]) -> dict[str, object]:
    """The parameters to bind: each declared one, from ``given`` (converted to its type) or its default.

    Args:
        query: The query.
        given: Values by name; strings are parsed as the declared type (``-p n=5``).

    Returns:
        Every declared parameter's value (DuckDB needs each ``$name`` of the statement bound).

    Raises:
        ParamError: A name the query does not declare, a required one missing, or a value of the wrong type.
    """
    declared = {p.name: p for p in query.params}
    if unknown := sorted(set(given) - set(declared)):
        known = ", ".join(p.signature for p in query.params) or "none"
        raise ParamError(query.name, f"unknown parameter {', '.join(unknown)} (its parameters: {known})")
    out: dict[str, object] = {}
    for p in query.params:
        if p.name not in given:
            if p.required:
                raise ParamError(query.name, f"parameter {p.name} ({p.type}) is required: -p {p.name}=VALUE")
            out[p.name] = p.default
            continue
        try:
            value = convert(given[p.name], p.type)
        except ValueError as exc:
            raise ParamError(query.name, f"parameter {p.name}: {exc}") from None
        if p.choices and value not in p.choices:
            raise ParamError(query.name, f"parameter {p.name}: {_show(value)} is not one of "
                                         f"{', '.join(_show(c) for c in p.choices)}")
        out[p.name] = value
    return out


def _package_files() -> dict[str, str]:
    folder = resources.files("loopgap.queries") / "sql"
    return {f"queries/sql/{f.name}": f.read_text(encoding="utf-8")
            for f in sorted(folder.iterdir(), key=lambda f: f.name) if f.name.endswith(".sql")}


@cache
def catalog() -> dict[str, NamedQuery]:
    """Every named query shipped in ``loopgap/queries/sql/``, by name (files parsed once per process).

    Raises:
        NamedQueryError: A file is malformed.
    """
    parsed = [parse_query(text, source) for source, text in _package_files().items()]
    return {q.name: q for q in parsed}


def get_query(name: str) -> NamedQuery:
    """The named query ``name``.

    Raises:
        UnknownQueryError: No such query (the message lists the known ones).
    """
    queries = catalog()
    if name not in queries:
        raise UnknownQueryError(name, tuple(queries))
    return queries[name]


def run_named(root: Store | str | Path | None, name: str, params: Mapping[str, object] | None = None,
              cfg: QueryConfig | None = None, timeout_s: float | None = None) -> pa.Table:
    """Run a named query over a store, in the same sandbox as ad-hoc SQL.

    Example::

        from loopgap.queries import run_named
        run_named("loopgap-store", "worst_routes", {"n": 3})
        run_named(open_store(), "metric_vs_ds", {"metric": "ID-NDS"})

    Args:
        root: A store root (default ``$LOOPGAP_STORE`` or ``./loopgap-store``) or an open
            :class:`~loopgap.store.Store` (its own limits apply; ``cfg`` is then ignored).
        name: The query's name (``loopgap query --list``).
        params: Parameter values by name; strings are parsed as the declared type.
        cfg: Limits (the ``[query]`` section).
        timeout_s: Overrides the configured timeout.

    Returns:
        The result as an Arrow table.

    Raises:
        UnknownQueryError: No such query.
        ParamError: The parameters do not fit the query.
        StoreError: No store there.
        QueryError: The query failed, timed out or ran out of memory.
    """
    from loopgap.queries.run import run_query
    from loopgap.store.api import Store

    query = get_query(name)
    values = bind(query, params or {})
    if isinstance(root, Store):
        return root.sql(query.sql, values, timeout_s=timeout_s)
    return run_query(root, query.sql, cfg, timeout_s, params=values)


#: The lines around the generated list of queries in docs/queries.md.
DOC_BEGIN = ("<!-- BEGIN named queries: generated from src/loopgap/queries/sql/*.sql by "
             "`python -m loopgap.queries docs/queries.md`; do not edit by hand -->")
DOC_END = "<!-- END named queries -->"


def _md(text: str) -> str:
    return text.replace("|", "\\|")


def catalog_markdown(queries: Mapping[str, NamedQuery] | None = None) -> str:
    """The named queries as Markdown: per query a heading, its description and a table of its parameters.

    Args:
        queries: The queries (default: :func:`catalog`).
    """
    out = [DOC_BEGIN, ""]
    for q in (queries if queries is not None else catalog()).values():
        out += [f"### `{q.name}`", "", _md(q.description), "",
                f"`loopgap query --name {q.name}`" + "".join(f" `-p {p.name}=...`" for p in q.params if p.required),
                ""]
        if q.params:
            out += ["| parameter | type | default | description |", "|---|---|---|---|"]
            for p in q.params:
                default = "required" if p.required else f"`{_show(p.default)}`"
                if p.choices:
                    default += " (one of " + ", ".join(f"`{_show(c)}`" for c in p.choices) + ")"
                out.append(f"| `{p.name}` | {p.type} | {default} | {_md(p.doc)} |")
            out.append("")
    out.append(DOC_END)
    return "\n".join(out) + "\n"


def splice_markdown(doc: str, block: str) -> str:
    """``doc`` with the text from :data:`DOC_BEGIN` to :data:`DOC_END` (inclusive) replaced by ``block``.

    Raises:
        ValueError: The markers are missing or out of order.
    """
    start, end = doc.find(DOC_BEGIN), doc.find(DOC_END)
    if start < 0 or end < start:
        raise ValueError(f"the document has no '{DOC_BEGIN}' ... '{DOC_END}' section")
    tail = doc[end + len(DOC_END):]
    return doc[:start] + block.rstrip("\n") + ("" if tail.startswith("\n") else "\n") + tail

