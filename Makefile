# Two commands set up a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
# Two stamps: the runtime (what `make demo` needs) and the dev extras on top (tests, linters, the DuckDB CLIs).
STAMP   = $(VENV)/.installed
DEV_STAMP = $(VENV)/.installed-dev
# The previous stable line's DuckDB CLI, for the test that the store's catalog opens in it. It has its own
# folder, since the current line's duckdb-cli (a dev extra) installs the same package name.
DUCKDB_CLI_PREV_VERSION = 1.5.6
DUCKDB_CLI_PREV_DIR = $(VENV)/opt/duckdb-cli-1.5
DUCKDB_CLI_PREV = $(DUCKDB_CLI_PREV_DIR)/duckdb_cli/duckdb
# av2-api, for benchmarks/bench_eval.py, without its dependencies (pinned in constraints.txt): its metadata asks
# for PyAV, kornia, nox, pyproj and opencv-python, which its detection eval does not import; what it does import
# comes with the dev extras (pyproject.toml).
AV2_NO_DEPS = av2
PYTEST_ARGS ?=
# Test processes for `make test` (pytest-xdist): one more than the CPUs this process may use. Many tests wait on
# subprocesses, a Dask cluster or a schedule, and with one worker per core the cores idled for a fifth of the run
# (2 cores: 737 s of wall time for 572 s of CPU each); three workers on two cores took 590 s against 685 s for
# two, in the same hour. 0 runs the tests in this process, for a debugger.
PYTEST_WORKERS ?= $(shell $(PYTHON) -c "import os; a = getattr(os, 'sched_getaffinity', None); \
	print((len(a(0)) if a else os.cpu_count() or 1) + 1)")

.PHONY: install install-dev demo test fuzz bench lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade "pip>=23.2"

# Reinstall when the project metadata or the pins change. torch comes from the pinned CPU wheel. The runtime
# alone: the dev extras (nuscenes-devkit, mypy, ruff, pytest, the DuckDB CLIs) took half of a fresh clone's
# `make demo`.
$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/python -m pip install -q -c constraints.txt -e .
	@touch $(STAMP)

# Everything, runtime included, so it also brings the runtime stamp up to date: `make test` then `make demo`
# installs nothing more, `make demo` then `make test` installs only the extras.
$(DEV_STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev]"
	$(BIN)/python -m pip install -q --no-deps --upgrade --target $(DUCKDB_CLI_PREV_DIR) \
		duckdb-cli==$(DUCKDB_CLI_PREV_VERSION)
	$(BIN)/python -m pip install -q --no-deps -c constraints.txt $(AV2_NO_DEPS)
	@touch $(STAMP) $(DEV_STAMP)

install: $(STAMP)

install-dev: $(DEV_STAMP)

demo: $(STAMP)
	$(BIN)/loopgap demo

# pytest exits 5 when it collects no test; that is a failure of the suite, not a pass, so it is reported.
# The catalog-compatibility test finds the previous line's DuckDB CLI through LOOPGAP_DUCKDB_CLI_PREV.
test: $(DEV_STAMP)
	@LOOPGAP_DUCKDB_CLI_PREV=$(abspath $(DUCKDB_CLI_PREV)) $(BIN)/python -m pytest -n $(PYTEST_WORKERS) $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

# The fuzz suite and the kill test at full size (1,200 damaged logs, 50 kills; CI runs a few hundred cases
# within `make test`). The totals are printed at the end and kept in $(FUZZ_REPORT).
FUZZ_REPORT ?= .pytest_cache/fuzz-report.json
fuzz: $(DEV_STAMP)
	@LOOPGAP_FUZZ=full LOOPGAP_FUZZ_REPORT=$(FUZZ_REPORT) $(BIN)/python -m pytest tests/fuzz $(PYTEST_ARGS); rc=$$?; \
	$(BIN)/python -c "import json, sys; a = json.load(open(sys.argv[1]))['all']; print('make fuzz:', \
	', '.join(f'{k} {a.get(k, 0)}' for k in ('cases', 'kills', 'tracebacks', 'lost good files', \
	'half-visible states', 'escapes', 'unclear messages', 'silent corruption', 'valid files refused', \
	'listed violations accepted', 'reruns unlike a clean run')))" $(FUZZ_REPORT); exit $$rc

bench: $(DEV_STAMP)
	@set -e; for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f; done

# mypy over all of src, and --strict over the pure kernels (metrics, statistics, geometry).
lint: $(DEV_STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/mypy src
	$(BIN)/mypy --strict src/loopgap/geometry.py src/loopgap/pipeline/metrics src/loopgap/pipeline/stats

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
