"""SQL over the store: ad-hoc queries in the store's sandbox (named queries come later)."""

from loopgap.queries.run import FORMATS, render, run_query, write_result

__all__ = ["FORMATS", "render", "run_query", "write_result"]
