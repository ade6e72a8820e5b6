"""SQL over the store: ad-hoc queries and named queries (``queries/sql/*.sql``), both in the store's sandbox.

``run_query(root, sql)`` runs one statement; ``run_named(root, name, params)`` runs a shipped query with typed
parameters (docs/queries.md lists them); ``catalog()`` gives every named query with its header.
"""

from loopgap.queries.named import (
    NamedQuery,
    NamedQueryError,
    Param,
    ParamError,
    UnknownQueryError,
    catalog,
    get_query,
    run_named,
)
from loopgap.queries.run import FORMATS, render, run_query, write_result

__all__ = [
    "FORMATS",
    "NamedQuery",
    "NamedQueryError",
    "Param",
    "ParamError",
    "UnknownQueryError",
    "catalog",
    "get_query",
    "render",
    "run_named",
    "run_query",
    "write_result",
]
