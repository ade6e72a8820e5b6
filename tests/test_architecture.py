"""ARCHITECTURE.md's layer order, enforced on the import graph (walked with ``ast``).

Layers, low to high: geometry, logs, tabular (the one table renderer) -> agent, pipeline.metrics, pipeline.stats ->
ingest, store -> pipeline -> queries, report, sim -> cli, batch (the batch job and its schedule), demo. A module
may import its own layer or lower ones, never higher. The pure-computation packages (geometry, pipeline.metrics
with the metric-name registry, pipeline.stats with the correlation and bootstrap kernels) import no IO library.
No module under pipeline/ holds more than 500 lines (issue 12).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "loopgap"

LAYER = {
    "_typing": 0, "_procs": 0, "errors": 0, "config": 0, "geometry": 0, "logs": 0, "tabular": 0, "routes": 0,
    "executors": 0,
    "agent": 1, "pipeline.metrics": 1, "pipeline.stats": 1,
    "ingest": 2, "store": 2,
    "pipeline": 3,
    "queries": 4, "report": 4, "sim": 4,
    "cli": 5, "demo": 5, "batch": 5, "__main__": 5, "__init__": 5,
}
IO_LIBRARIES = {"pyarrow", "polars", "duckdb", "mcap", "orjson", "json", "pathlib", "os", "shutil", "io",
                "matplotlib", "dask", "distributed", "fsspec", "sqlite3"}
PURE = ("geometry", "pipeline.metrics", "pipeline.stats")
#: The most lines a module under pipeline/ may hold: past it a module has more than one job (issue 12).
MAX_PIPELINE_LINES = 500


def _unit(module: str) -> str:
    """The layer unit of a dotted module name below loopgap (longest match wins)."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in LAYER:
            return key
    raise KeyError(module)


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def _imports(path: Path, module: str) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = []
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ("loopgap." + package).split(".")
                base = base[: len(base) - (node.level - 1)]
                names.append(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                names.append(node.module)
    return names


MODULES = _modules()


def test_there_are_modules_to_check() -> None:
    assert len(MODULES) > 5


@pytest.mark.parametrize(("module", "path"), MODULES, ids=[m for m, _ in MODULES])
def test_no_upward_imports(module: str, path: Path) -> None:
    own = LAYER[_unit(module)]
    for name in _imports(path, module):
        if not name.startswith("loopgap.") and name != "loopgap":
            continue
        target = name.removeprefix("loopgap.").removeprefix("loopgap")
        if not target:
            continue
        other = _unit(target)
        assert LAYER[other] <= own, f"{module} (layer {own}) imports {name} (layer {LAYER[other]})"


@pytest.mark.parametrize(("module", "path"), [(m, p) for m, p in MODULES if _unit(m) in PURE],
                         ids=[m for m, _ in MODULES if _unit(m) in PURE])
def test_pure_packages_import_no_io(module: str, path: Path) -> None:
    for name in _imports(path, module):
        root = name.split(".")[0]
        assert root not in IO_LIBRARIES, f"{module} is pure computation but imports {name}"


def test_the_statistics_kernels_are_pure() -> None:
    pure = {m for m, _ in MODULES if _unit(m) in PURE}
    assert {"pipeline.stats.bootstrap", "pipeline.stats.correlation", "pipeline.metrics.names"} <= pure


@pytest.mark.parametrize("path", sorted((SRC / "pipeline").rglob("*.py")), ids=lambda p: str(p.relative_to(SRC)))
def test_pipeline_modules_stay_small(path: Path) -> None:
    lines = len(path.read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_PIPELINE_LINES, f"{path.relative_to(SRC)} has {lines} lines; split it along its sections"


def _rich_table_imports(path: Path) -> list[str]:
    """``import rich.table``, ``from rich.table import ...`` and ``from rich import table`` in one file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name == "rich.table" or a.name.startswith("rich.table.")]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            if node.module == "rich.table" or node.module.startswith("rich.table."):
                found.append(node.module)
            elif node.module == "rich" and any(a.name == "table" for a in node.names):
                found.append("rich.table")
    return found


def test_only_tabular_builds_rich_tables() -> None:
    """Every terminal table is a TableSpec rendered by ``tabular.to_rich`` (issue 12: one table renderer), so
    markup-safe cells, piped widths and piped trailing whitespace are handled in one place."""
    offenders = {str(p.relative_to(SRC)): names for m, p in MODULES if m != "tabular"
                 for names in [_rich_table_imports(p)] if names}
    assert not offenders, f"build a tabular.TableSpec and render it with to_rich instead: {offenders}"
    assert _rich_table_imports(SRC / "tabular.py") == ["rich.table"], "the check no longer sees tabular's import"
