"""Run the app in-process (lifespan included) and talk to it over httpx."""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass
from typing import Any

import httpx
from fastapi import FastAPI
from sqlalchemy import event
from sqlalchemy.orm import Session

from exotune.server.app import create_app
from exotune.server.db.engine import transaction
from exotune.server.db.models import ThresholdSetRow
from exotune.server.settings import Settings

API = "/api/v1"


@dataclass
class Api:
    """A running app and a client for it."""

    app: FastAPI
    client: httpx.AsyncClient

    @contextmanager
    def db(self) -> Iterator[Session]:
        """A committed unit of work on the app's database (for factories and checks)."""
        with transaction(self.app.state.sessions) as session:
            yield session


@asynccontextmanager
async def serving(settings: Settings) -> AsyncIterator[Api]:
    """Start the app for ``settings`` (schema migrated) and yield a client for it."""
    app = create_app(settings, migrate=True)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            yield Api(app, client)


def bearer(token: str) -> dict[str, str]:
    """The Authorization header for a bearer token."""
    return {"Authorization": f"Bearer {token}"}


def acknowledging(set_view: dict[str, Any]) -> dict[str, list[str]]:
    """The approval body's ``approve_despite`` for a set: what its verdict asks to confirm.

    A set is judged before it can be signed (issue 16): a manual one on a subject without
    labelled trials is unproven, one that changes nothing there is not offered either.
    Tests about other things than the verdict approve such sets by confirming that.
    """
    return {"approve_despite": list(set_view["metrics"].get("approve_despite") or [])}


def acknowledging_stored(api: Api, set_id: int) -> dict[str, list[str]]:
    """:func:`acknowledging` for a set by id, from the database."""
    with api.db() as session:
        metrics = session.get_one(ThresholdSetRow, set_id).metrics
    return {"approve_despite": list(metrics.get("approve_despite") or [])}


@contextmanager
def statements(api: Api) -> Iterator[list[str]]:
    """The SQL statements the app's engine runs inside the block (to count queries per page)."""
    seen: list[str] = []

    def count(_conn: Any, _cursor: Any, statement: str, *_args: Any) -> None:
        seen.append(statement)

    engine = api.app.state.engine
    event.listen(engine, "before_cursor_execute", count)
    try:
        yield seen
    finally:
        event.remove(engine, "before_cursor_execute", count)
