"""SQL over the store: ad-hoc queries on a read-only DuckDB connection (named queries come later)."""

from loopgap.queries.run import FORMATS, render, run_query

__all__ = ["FORMATS", "render", "run_query"]
