"""The package's public API (issue 13): ``dir(loopgap)`` lists it, ``__all__`` matches, and ``import loopgap``
stays cheap (a simulator or ingest worker imports it): nothing is imported until a name is used."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import loopgap
from loopgap import errors

_SRC = Path(__file__).resolve().parents[1] / "src"

#: What a user reaches for: the store, the queries, the version and the errors they catch.
PUBLIC = {"__version__", "open_store", "Store", "run_query", "run_named", "LoopgapError", "ConfigError",
          "StoreError", "QueryError", "UnknownTableError", "IngestError", "SimError", "ParamError",
          "UnknownQueryError"}


def test_dir_lists_the_public_api_and_matches_all() -> None:
    assert set(dir(loopgap)) == set(loopgap.__all__)
    assert sorted(loopgap.__all__) == loopgap.__all__ == sorted(set(loopgap.__all__))
    assert set(loopgap.__all__) >= PUBLIC
    assert set(loopgap.__all__) == {"__version__", *loopgap._LAZY}


@pytest.mark.parametrize("name", sorted(loopgap._LAZY))
def test_every_listed_name_resolves(name: str) -> None:
    value = getattr(loopgap, name)
    assert value is not None
    if name.endswith("Error"):
        assert issubclass(value, errors.LoopgapError), "every error a user catches has the one root"


def test_unknown_table_error_is_a_key_error() -> None:
    assert issubclass(loopgap.UnknownTableError, KeyError)


def test_unknown_attribute_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        loopgap.nope  # type: ignore[attr-defined]  # noqa: B018


def _fresh(code: str) -> str:
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(_SRC), "PATH": "/usr/bin:/bin"})
    return res.stdout.strip()


def test_import_loopgap_imports_nothing_else() -> None:
    # Before: `from typing import Any` made typing (and re) about 85 % of `import loopgap`.
    loaded = _fresh("import sys; before = set(sys.modules); import loopgap; "
                    "print(sorted(set(sys.modules) - before))")
    assert loaded == "['loopgap']"


def test_names_load_on_first_use_only() -> None:
    out = _fresh("import sys, loopgap; print('duckdb' in sys.modules, 'polars' in sys.modules); "
                 "loopgap.QueryError; print('duckdb' in sys.modules); loopgap.open_store; "
                 "print('polars' in sys.modules)")
    assert out.split() == ["False", "False", "False", "True"]
