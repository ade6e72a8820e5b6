"""``<root>/README.md``: what a store holds and how to open it, for whoever finds the folder.

Written with the catalog (:func:`~loopgap.store.catalog.refresh_catalog`, so at a store's first ingest and
whenever its tables change), from :data:`~loopgap.store.schemas.TABLES` and
:data:`~loopgap.store.views.VIEWS`: it never describes a table the store does not have.
"""

from __future__ import annotations

from loopgap.store.layout import CATALOG_FILE
from loopgap.store.schemas import SCHEMA_VERSION, TABLES
from loopgap.store.views import VIEWS


def store_readme() -> str:
    """The README of a store (Markdown); the same for every store of this schema version, so it changes only
    when loopgap does."""
    lines = [
        "# A loopgap store",
        "",
        "Closed-loop driving episodes (one MCAP log per detector x route), ingested by `loopgap ingest`, and",
        "what `loopgap recompute` derived from them. Written by loopgap (and rewritten by newer versions).",
        f"Schema version {SCHEMA_VERSION}; every column, with units and frames: `loopgap schema`, or",
        "docs/tables.md in the loopgap repository.",
        "",
        "## Tables",
        "",
        "| table | where | what |",
        "|---|---|---|",
    ]
    for name, s in TABLES.items():
        where = ("tables/" if s.kind == "base" else "derived/") + name + "/" + \
            "".join(f"{k}=<{k}>/" for k in s.partition_by)
        lines.append(f"| `{name}` | `{where}` | {s.doc.replace('|', '/')} |")
    lines += ["", "Views (in the catalog and in `loopgap query`):", ""]
    lines += [f"- `{v.name}`: {v.doc}" for v in VIEWS.values()]
    lines += [
        "- `manifest`: one row per ingested (or quarantined) file, from `manifest/*.json`.",
        "",
        "Each table is a folder of Parquet files in Hive's layout: the partition column (`model`) is in the",
        "directory names (`model=pointpillars@36h`), not inside the files, which is what every reader below",
        "expects. Files whose names start with `.` are being written; readers skip them.",
        "",
        "## Opening it",
        "",
        "From this folder:",
        "",
        "```console",
        f"$ duckdb {CATALOG_FILE} -c \"select model, avg(driving_score) as ds from outcome group by model\"",
        "$ loopgap query \"from outcome limit 5\"      # the same SQL, read-only and sandboxed",
        "$ loopgap query --list                      # named queries",
        "```",
        "",
        "```python",
        "import duckdb, pandas as pd, polars as pl, pyarrow.dataset as ds",
        "",
        "pd.read_parquet(\"tables/detections\")                                  # pandas",
        "pl.scan_parquet(\"tables/detections\").collect()                        # polars",
        "ds.dataset(\"tables/detections\", partitioning=\"hive\").to_table()        # pyarrow",
        "duckdb.sql(\"from read_parquet('tables/detections/*/*.parquet', hive_partitioning = true)\")",
        "duckdb.connect(\"catalog.duckdb\", read_only=True).sql(\"from outcome\")  # the views, by name",
        "",
        "import loopgap",
        "with loopgap.open_store(\".\") as store:                                # loopgap's API",
        "    store.table(\"detections\")                                         # polars LazyFrame",
        "    store.sql(\"from outcome where route_id = $r\", {\"r\": 3})           # Arrow table",
        "```",
        "",
        f"`{CATALOG_FILE}` holds views only, over this folder's absolute path, and opens in DuckDB 1.4 and",
        "newer. If the store was moved or copied, its views refuse to read (so a copy never reads the original's",
        "files) until `loopgap status --store <here>` rebuilds the catalog for the new place. Count episodes",
        "with `outcome`, not `outcomes`: `outcomes` keeps every source's outcome (a log's own and each imported",
        "leaderboard run), `outcome` the one that counts.",
        "",
        "## Also here",
        "",
        "- `report/`: the report `loopgap recompute` publishes (`report/report.html`); a symlink to a hidden",
        "  `.report.<id>/` folder, swapped whole when a new report is ready.",
        "- `runs/`: one JSON record per run of the batch job (`loopgap recompute`, `loopgap schedule`): start,",
        "  end, status, the stages that ran; `loopgap status` shows the last ones.",
        "- `manifest/`: the ingested files and the pipeline's fingerprints; `.lock`: the one-writer lock.",
        "",
    ]
    return "\n".join(lines)
