"""``/trials/{id}/live``: a WebSocket that streams a trial's new chunks, label changes and stop.

Authentication is the browser's session cookie (or a user's bearer token); it and the
trial are read in a worker thread, in a short transaction of their own, so an open
socket holds no database connection. The Origin header, when sent, must be this server's
own (a page of another site must not ride on the cookie: cross-site WebSocket hijacking).
Both refusals are policies of authz.py.

The socket is accepted, then refused with a close code when it has to be (a browser sees
the code only after the handshake): 4403 foreign Origin (or a password that must be changed
first, authz.require_password_current), 4401 not logged in (also when the
login ends while the socket is open: it is checked again before every ping), 4404 no such
trial; 1013 when the client reads too slowly, or when messages of other server processes
may have been lost in a Redis outage (reconnect, refetch); 1011 no database.
Messages are listed in docs/api.md and built by services/live.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request, WebSocket
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from .. import authz
from ..db.engine import transaction
from ..deps import SESSION_COOKIE
from ..errors import AuthenticationError, ForbiddenError, NotFoundError
from ..push.live import LiveHub, LiveOverflowError, Subscription
from ..schemas.trials import TrialOut
from ..services import auth, live, sessions
from ..services.auth import TokenKind

router = APIRouter(tags=["sessions and trials"])

PING_S = 15.0  # a ping message this often, traffic or not
SEND_TIMEOUT_S = 10.0  # a client that takes longer to take one message is too slow
CLOSE_TIMEOUT_S = 2.0
CLOSE_FOREIGN_ORIGIN = 4403
CLOSE_UNAUTHENTICATED = 4401
CLOSE_NOT_FOUND = 4404
CLOSE_TRY_LATER = 1013
CLOSE_SERVER_ERROR = 1011
TOO_SLOW = "Too slow: messages were dropped; reconnect and fetch the trial again."
MAX_REASON_BYTES = 123  # the WebSocket protocol's limit on a close reason


def get_live_hub(request: Request) -> LiveHub:
    """The in-process hub of live trial events."""
    hub: LiveHub = request.app.state.live_hub
    return hub


LiveHubDep = Annotated[LiveHub, Depends(get_live_hub)]


def _credentials(websocket: WebSocket) -> Credentials | None:
    """A bearer token from the Authorization header, else the session cookie."""
    scheme, _, token = websocket.headers.get("authorization", "").partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return token.strip(), "bearer"
    cookie = websocket.cookies.get(SESSION_COOKIE)
    return (cookie, "cookie") if cookie else None


Credentials = tuple[str, TokenKind]


def _open(
    factory: sessionmaker[Session],
    credentials: Credentials | None,
    trial_id: int,
    *,
    max_age_days: int,
) -> dict[str, Any]:
    """Authenticate (AuthenticationError; ForbiddenError while the password must be changed)
    and read the trial (NotFoundError) as JSON."""
    token, kind = authz.require_socket_login(credentials)
    with transaction(factory) as session:
        user = auth.authenticate(session, token=token, kind=kind).user
        authz.require_password_current(user, max_age_days=max_age_days)
        summary = sessions.trial_summary(session, trial_id=trial_id)
        return TrialOut.model_validate(summary).model_dump(mode="json")


def _check(factory: sessionmaker[Session], credentials: Credentials) -> None:
    """Authenticate again (AuthenticationError once logged out, expired or deactivated)."""
    with transaction(factory) as session:
        auth.authenticate(session, token=credentials[0], kind=credentials[1])


def _reason(text: str) -> str:
    """``text`` cut to the close-reason limit (whole characters)."""
    data = text.encode("utf-8")[:MAX_REASON_BYTES]
    return data.decode("utf-8", errors="ignore")


async def _close(websocket: WebSocket, code: int, reason: str) -> None:
    """Close the socket; a client that has gone or does not read is left behind."""
    with contextlib.suppress(Exception):  # already closed, or the transport is stuck
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            await websocket.close(code, _reason(reason))


async def _until_disconnect(websocket: WebSocket) -> None:
    """Read (and ignore) what the client sends until it disconnects."""
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return


async def _forward(
    websocket: WebSocket, subscription: Subscription, check: Callable[[], None]
) -> None:
    """Send the hub's messages and a ping every ``PING_S``; 1013 for a slow client.

    Before each ping the login is checked again (``check``, in a worker thread): a user
    who logged out or was deactivated stops receiving within ``PING_S`` (4401).
    """
    loop = asyncio.get_running_loop()
    next_ping = loop.time() + PING_S
    while True:
        message: dict[str, Any] | None = None
        if loop.time() < next_ping:  # checked first: steady traffic must not starve the ping
            try:
                message = await subscription.next(timeout_s=next_ping - loop.time())
            except LiveOverflowError as exc:  # too slow, or messages of others were lost
                await _close(websocket, CLOSE_TRY_LATER, exc.reason or TOO_SLOW)
                return
        if message is None:
            try:
                await run_in_threadpool(check)
            except AuthenticationError as exc:
                await _close(websocket, CLOSE_UNAUTHENTICATED, exc.message)
                return
            except SQLAlchemyError:  # a passing database failure: check at the next ping
                pass
            message, next_ping = live.ping(), loop.time() + PING_S
        try:
            async with asyncio.timeout(SEND_TIMEOUT_S):
                await websocket.send_text(json.dumps(message, allow_nan=False))
        except TimeoutError:
            await _close(websocket, CLOSE_TRY_LATER, TOO_SLOW)
            return
        except (WebSocketDisconnect, RuntimeError, OSError):  # the client went away
            return


async def _serve(
    websocket: WebSocket, subscription: Subscription, check: Callable[[], None]
) -> None:
    """Forward messages until the client disconnects (or is closed: slow, logged out)."""
    tasks = {
        asyncio.create_task(_until_disconnect(websocket)),
        asyncio.create_task(_forward(websocket, subscription, check)),
    }
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        # wait, not gather: if this task is cancelled meanwhile (the server stops), it
        # raises the canceller's CancelledError, not one of a child's making.
        await asyncio.wait(tasks)
    for task in tasks:
        error = None if task.cancelled() else task.exception()
        if error is not None:
            raise error


@router.websocket("/trials/{trial_id}/live")
async def trial_live(websocket: WebSocket, trial_id: int) -> None:
    """Stream a trial live: hello (the trial), then chunk, label and trial messages, pings."""
    hub: LiveHub = websocket.app.state.live_hub
    factory: sessionmaker[Session] = websocket.app.state.sessions
    credentials = _credentials(websocket)
    refusal: tuple[int, str] | None = None
    # Subscribed before the trial is read: whatever is stored after the hello's snapshot
    # arrives as a message (a chunk may come both ways; the client keys chunks by seq).
    with hub.subscribe(trial_id) as subscription:
        try:
            headers = websocket.headers
            authz.require_same_origin(headers.get("origin"), headers.get("host", ""))
            max_age_days = websocket.app.state.settings.password_max_age_days
            trial = await run_in_threadpool(
                _open, factory, credentials, trial_id, max_age_days=max_age_days
            )
        except ForbiddenError as exc:
            refusal = (CLOSE_FOREIGN_ORIGIN, exc.message)
        except AuthenticationError as exc:
            refusal = (CLOSE_UNAUTHENTICATED, exc.message)
        except NotFoundError as exc:
            refusal = (CLOSE_NOT_FOUND, exc.message)
        except SQLAlchemyError:
            refusal = (CLOSE_SERVER_ERROR, "The database is not reachable; try again.")
        await websocket.accept()
        if refusal is not None:
            await _close(websocket, *refusal)
            return
        await websocket.send_text(json.dumps(live.hello(trial), allow_nan=False))
        assert credentials is not None  # _open refused the socket otherwise
        await _serve(websocket, subscription, functools.partial(_check, factory, credentials))
