"""The reliability suites' shared fixtures are those of the API tests."""

from __future__ import annotations

from exotune.server.settings import Settings

from .conftest import FULL, budget


def test_budget_follows_the_run_kind() -> None:
    assert budget(3, 300) == (300 if FULL else 3)


def test_the_api_fixtures_reach_these_suites(settings: Settings) -> None:
    assert settings.data_dir.name == "data"
