"""Views over the store's tables that every SQL client sees: the catalog, ``loopgap query``, :meth:`Store.sql`.

A view here is SQL over the tables' own views (:data:`~loopgap.store.schemas.TABLES`), with the tables it
reads, so the sandbox can give those their real views when a query names it.

``outcome``: exactly one row per (model, route_id, repetition), the one that counts. The ``outcomes`` table
keeps every outcome that was ingested (a log's own ``/episode/outcome``, each imported leaderboard record),
so a join on it counts an episode once per source. The precedence rule, in order:

1. a leaderboard record beats the log's own outcome: the leaderboard is the official scorer;
2. then the newest ``recorded_at`` (the source file's modification time when it was ingested): a re-run
   leaderboard's newest checkpoint, or a re-recorded log, wins;
3. then the larger ``source_id``: a tie-break with no meaning, only so that the choice never depends on the
   order files were read in.

``source`` says which kind won (``log`` or ``leaderboard``), ``candidates`` how many rows competed.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class View:
    """A named view: its SQL over table views, the tables it reads, and a one-line description."""

    name: str
    sql: str
    reads: tuple[str, ...]
    doc: str


#: The window ordering of the precedence rule (the module docstring); the first row of a key wins.
OUTCOME_ORDER = "(origin = 'leaderboard') DESC, recorded_at DESC NULLS LAST, source_id DESC"
OUTCOME_KEY = ("model", "route_id", "repetition")


def outcome_sql(source: str = "outcomes") -> str:
    """The ``outcome`` view's SELECT over a relation with the ``outcomes`` columns (named ``source``)."""
    key = ", ".join(OUTCOME_KEY)
    return (f"SELECT *, origin AS source, count(*) OVER (PARTITION BY {key}) AS candidates FROM {source} "
            f"QUALIFY row_number() OVER (PARTITION BY {key} ORDER BY {OUTCOME_ORDER}) = 1")


OUTCOME = View(name="outcome", sql=outcome_sql(), reads=("outcomes",),
               doc="One outcome per (model, route_id, repetition), chosen by the precedence rule of "
                   "docs/tables.md: leaderboard over log, then the newest recorded_at, then source_id.")

VIEWS: dict[str, View] = {v.name: v for v in (OUTCOME,)}
