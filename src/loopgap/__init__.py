"""loopgap: which offline 3D-detection metric predicts closed-loop driving.

The Python entry point to a store is :func:`open_store`::

    import loopgap
    store = loopgap.open_store("loopgap-store")
    store.table("detections").filter(...).collect()      # polars
    store.sql("select model, value as nds from model_metrics where metric = 'NDS' and class = 'all' "
              "and distance_bin = 'all' and aggregation = 'route_mean' order by nds desc")
    loopgap.run_named(store, "worst_routes", {"n": 3})   # a shipped query (`loopgap query --list`)

Every error loopgap raises on purpose is a :class:`LoopgapError`; the subclasses exported here say which
layer failed (an unknown table is an :class:`UnknownTableError`, also a ``KeyError``).

The names are resolved on first use: ``import loopgap`` loads nothing else (not even ``typing``), since a
simulator or ingest worker imports the package and has no use for pyarrow, polars or DuckDB.
"""

__version__ = "0.1.0"

#: Public name -> the module it is imported from on first use.
_LAZY: dict[str, str] = {
    "open_store": "loopgap.store.api",
    "Store": "loopgap.store.api",
    "run_query": "loopgap.queries",
    "run_named": "loopgap.queries",
    "evaluate": "loopgap.pipeline.eval",
    "LoopgapError": "loopgap.errors",
    "ConfigError": "loopgap.errors",
    "CorruptLogError": "loopgap.errors",
    "IngestError": "loopgap.errors",
    "LogFormatError": "loopgap.errors",
    "LogReadError": "loopgap.errors",
    "LogValidationError": "loopgap.errors",
    "QueryError": "loopgap.errors",
    "SchemaMismatchError": "loopgap.errors",
    "SimError": "loopgap.errors",
    "StoreError": "loopgap.errors",
    "UnknownTableError": "loopgap.errors",
    "ParamError": "loopgap.queries",
    "UnknownQueryError": "loopgap.queries",
}

# A literal list, so that static tools (mypy, pyright, IDEs) see the exports; tests/test_api.py holds it to
# _LAZY.
__all__ = [
    "ConfigError",
    "CorruptLogError",
    "IngestError",
    "LogFormatError",
    "LogReadError",
    "LogValidationError",
    "LoopgapError",
    "ParamError",
    "QueryError",
    "SchemaMismatchError",
    "SimError",
    "Store",
    "StoreError",
    "UnknownQueryError",
    "UnknownTableError",
    "__version__",
    "evaluate",
    "open_store",
    "run_named",
    "run_query",
]

# typing.TYPE_CHECKING without importing typing (mypy treats any name TYPE_CHECKING as true).
TYPE_CHECKING = False
if TYPE_CHECKING:
    from loopgap.errors import (
        ConfigError,
        CorruptLogError,
        IngestError,
        LogFormatError,
        LogReadError,
        LogValidationError,
        LoopgapError,
        QueryError,
        SchemaMismatchError,
        SimError,
        StoreError,
        UnknownTableError,
    )
    from loopgap.pipeline.eval import evaluate
    from loopgap.queries import ParamError, UnknownQueryError, run_named, run_query
    from loopgap.store.api import Store, open_store


def __getattr__(name: str) -> object:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'loopgap' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # resolved once; later lookups do not come back here
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
