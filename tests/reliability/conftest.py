"""Reliability and security evidence (docs/reliability.md): fuzzing, authorization, limits,
load, lost acknowledgements, faults, hostile inputs.

The normal test command runs a quick, bounded subset of every suite; the full run is
``EXOTUNE_RELIABILITY=full .venv/bin/python -m pytest tests/reliability`` (more examples,
longer load). The databases and services are those of the API tests (tests/api/conftest.py):
SQLite always, PostgreSQL, Redis and Mosquitto on loopback, required under .ci/run.
"""

from __future__ import annotations

import os

from api.conftest import (  # noqa: F401  (fixtures shared with the API tests)
    anyio_backend,
    api,
    broker,
    postgres_template,
    postgres_url,
    redis_url,
    settings,
    sqlite_template,
)

FULL = os.environ.get("EXOTUNE_RELIABILITY") == "full"


def budget(quick: int, full: int) -> int:
    """How many examples, requests or seconds a suite spends: quick by default, else full."""
    return full if FULL else quick
