# The two set-up commands of the README are `make demo` and `make test`;
# both create .venv themselves on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint typecheck unit bench clean

$(STAMP): pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/exotune serve --demo

lint: $(STAMP)
	$(BIN)/ruff check backend frontend migrations tests benchmarks scripts setup.py
	$(BIN)/ruff format --check backend frontend migrations tests benchmarks scripts setup.py

typecheck: $(STAMP)
	$(BIN)/mypy

# pytest on PYTEST_WORKERS pytest-xdist workers: the tests wait on servers, browsers and
# sleeps as much as they compute, so a worker more than the 2 cores should pay; 3 is provisional
# until measured on an idle machine (docs/benchmarks.md, "Test suite wall time"). A file stays on
# one worker (its module fixtures: one demo server, one wheel); each worker has its own
# databases, Redis number, temporary directories and ports (tests/*/conftest.py). Tests marked
# `serial` (load figures; kills, restarts and full disks) run afterwards, alone. Either pass
# fails the target on a failed test or when it collects nothing (pytest exits 5).
# `make unit PYTEST_WORKERS=0` runs the first pass in one process.
PYTEST_WORKERS ?= 3

unit: $(STAMP)
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder -m "not serial"
	$(BIN)/python -m pytest -m serial

test: lint typecheck unit

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_core.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
