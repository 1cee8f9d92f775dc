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

# openapi-python-client in a venv of its own: every release pins typer < 0.28 and httpx < 0.29,
# older than the CLI needs (cli/common.py). tests/api/test_generated_client.py runs it.
CLIENTS_VENV := .venv-clients
CLIENTS_STAMP := $(CLIENTS_VENV)/.installed

$(CLIENTS_STAMP): clients/requirements.txt
	$(PYTHON) -m venv $(CLIENTS_VENV)
	$(CLIENTS_VENV)/bin/pip install --quiet --upgrade pip
	$(CLIENTS_VENV)/bin/pip install --quiet -r clients/requirements.txt
	touch $(CLIENTS_STAMP)

# The official AsyncAPI parser (clients/asyncapi: its exact version in package.json, every
# dependency pinned with its hash in package-lock.json; no install scripts run), which
# tests/api/test_asyncapi.py runs on the published AsyncAPI document. Without npm nothing is
# installed and that test skips, unless EXOTUNE_REQUIRE_NODE=1 (CI) makes it fail.
ASYNCAPI_DIR := clients/asyncapi
ASYNCAPI_STAMP := $(ASYNCAPI_DIR)/node_modules/.installed

$(ASYNCAPI_STAMP): $(ASYNCAPI_DIR)/package.json $(ASYNCAPI_DIR)/package-lock.json
	@if command -v npm >/dev/null; then \
		npm ci --prefix $(ASYNCAPI_DIR) --ignore-scripts --no-audit --no-fund --loglevel=error \
			&& touch $@; \
	else \
		echo "npm not found: the AsyncAPI parser is not installed (tests/api/test_asyncapi.py skips)"; \
	fi

demo: $(STAMP)
	$(BIN)/exotune serve --demo

lint: $(STAMP)
	$(BIN)/ruff check backend frontend migrations tests benchmarks scripts setup.py
	$(BIN)/ruff format --check backend frontend migrations tests benchmarks scripts setup.py

typecheck: $(STAMP)
	$(BIN)/mypy

# pytest in two passes: every test not marked `serial`, then the `serial` ones (the load suite;
# kills, restarts and full disks) apart from them. Either pass fails the target on a failed test
# or when it collects nothing (pytest exits 5). The first pass runs on PYTEST_WORKERS pytest-xdist
# workers (a whole file per worker; each worker has its own databases, Redis number, temporary
# directories and ports: tests/*/conftest.py); PYTEST_WORKERS=0 runs it in one process. On the
# 2-core machine 2 workers took the first pass from ~80 to ~39 min: one process left a core idle
# through the API, unit and CLI files (docs/benchmarks.md, "Test suite wall time"). The serial
# pass runs its 14 tests on SERIAL_WORKERS workers, test by test (`--dist load`): one at a time
# they took 11 min; two at once, a core each, is what they were kept apart from the other 2 300
# for (beside 4 workers on a starved machine their kills and restarts ran past their waits).
PYTEST_WORKERS ?= 2
SERIAL_WORKERS ?= 2

unit: $(STAMP) $(CLIENTS_STAMP) $(ASYNCAPI_STAMP)
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder -m "not serial"
	$(BIN)/python -m pytest -n $(SERIAL_WORKERS) --dist load -m serial

test: lint typecheck unit

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_core.py

clean:
	rm -rf $(VENV) $(CLIENTS_VENV) $(ASYNCAPI_DIR)/node_modules .pytest_cache .mypy_cache .ruff_cache
