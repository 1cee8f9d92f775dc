"""Fixtures of the device tests: a signing key and one real server for the session."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from .helpers import Clinic, start_clinic


@pytest.fixture
def signing_key() -> Ed25519PrivateKey:
    """A fresh server signing key."""
    return Ed25519PrivateKey.generate()


@pytest.fixture(scope="session")
def clinic(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Clinic]:
    """One ``exotune serve`` process (SQLite) shared by the tests that only add to it."""
    found = start_clinic(tmp_path_factory.mktemp("clinic") / "data")
    try:
        yield found
    finally:
        found.server.stop()
