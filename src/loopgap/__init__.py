"""loopgap: which offline 3D-detection metric predicts closed-loop driving.

The Python entry point to a store is :func:`open_store`::

    import loopgap
    store = loopgap.open_store("loopgap-store")
    store.table("detections").filter(...).collect()      # polars
    store.sql("select model, avg(value) from episode_metrics where metric = 'NDS' group by model")
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["__version__", "open_store"]


def __getattr__(name: str) -> Any:
    # Lazy, so that `import loopgap.sim` in a simulator worker does not pay for pyarrow, polars and DuckDB.
    if name == "open_store":
        from loopgap.store import open_store

        return open_store
    raise AttributeError(f"module 'loopgap' has no attribute {name!r}")
