# Two commands set up a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: install demo test fuzz bench lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade "pip>=23.2"

# Reinstall when the project metadata or the pins change. torch comes from the pinned CPU wheel.
$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev]"
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/loopgap demo

# pytest exits 5 when it collects no test; that is a failure of the suite, not a pass, so it is reported.
test: $(STAMP)
	@$(BIN)/python -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

# The fuzz suite and the kill test at full size (1,200 damaged logs, 50 kills; CI runs a few hundred cases
# within `make test`). The totals are printed at the end and kept in $(FUZZ_REPORT).
FUZZ_REPORT ?= .pytest_cache/fuzz-report.json
fuzz: $(STAMP)
	@LOOPGAP_FUZZ=full LOOPGAP_FUZZ_REPORT=$(FUZZ_REPORT) $(BIN)/python -m pytest tests/fuzz $(PYTEST_ARGS); rc=$$?; \
	$(BIN)/python -c "import json, sys; a = json.load(open(sys.argv[1]))['all']; print('make fuzz:', \
	', '.join(f'{k} {a.get(k, 0)}' for k in ('cases', 'kills', 'tracebacks', 'lost good files', \
	'half-visible states', 'escapes', 'unclear messages', 'silent corruption', 'valid files refused', \
	'listed violations accepted', 'reruns unlike a clean run')))" $(FUZZ_REPORT); exit $$rc

bench: $(STAMP)
	@set -e; for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f; done

# mypy over all of src, and --strict over the pure kernels (metrics, statistics, geometry).
lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/mypy src
	$(BIN)/mypy --strict src/loopgap/geometry.py src/loopgap/pipeline/metrics src/loopgap/pipeline/stats

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
