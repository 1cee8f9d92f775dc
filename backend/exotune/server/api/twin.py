"""The device twin (docs/device-channel.md): ``/device/state`` and ``/device/signing-key``.

A device reads its desired state (``GET /device/state``), reports what it applied
(``POST /device/state/reported``) and fetches the key its documents are signed with
(``GET /device/signing-key``). Chunk uploads under the same ``/device`` prefix are
api/ingest.py's; the registry of devices (``/devices``) is api/devices.py's.

``GET /device/state`` is a long-poll. What it reads is kept in memory until the device's
state may have changed (push/twin_cache.py), so a poll of an unchanged twin is answered
without the database: a 304 sends kept headers, a 200 kept bytes. When it must read, it
does not use the request's database session: it authenticates and reads in a worker
thread, in its own short transaction, and waits on the event loop in between, so a waiting
request holds neither a database connection nor a thread. It wakes when the device is
notified: a route of this process committed a change for it (the TwinHub), another process
did (through Redis), or the audit log shows one (push/twin_watch.py, each second), and when
the kept answer expires.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import APIRouter, BackgroundTasks, Request, Response
from pydantic import Field, TypeAdapter, ValidationError
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from .. import push
from ..db.engine import transaction
from ..deps import DEVICE_SCHEME, DeviceAuth, SessionDep, SigningKeyDep, device_token_of
from ..errors import InvalidInputError
from ..handlers import describe_validation_errors
from ..push.hub import TwinHub
from ..push.twin_cache import Served, TwinCache
from ..schemas.twin import ReportIn, ReportOut, SigningKeyOut, TwinOut
from ..services import devices, reported_state, twin
from ..services.security import token_digest
from ..services.signing import SigningKey
from . import RETRY_AFTER, documented, with_headers

router = APIRouter(prefix="/device", tags=["device twin"], lifespan=push.lifespan)

_NO_CACHE = {"Cache-Control": "no-cache"}


@router.get("/signing-key")
def get_signing_key(key: SigningKeyDep) -> SigningKeyOut:
    """Return the public key that signs threshold documents (no login needed)."""
    return SigningKeyOut.model_validate(key.public_info())


def _read(
    factory: sessionmaker[Session], key: SigningKey, token: str, *, max_age_s: float
) -> Served:
    """Authenticate (401), stamp ``last_seen_at``, and read the device's twin (a thread)."""
    with transaction(factory) as session:
        device = devices.authenticate_device(session, token=token)
        reported_state.mark_seen(device)
        desired = twin.desired_state(session, device=device, key=key)
        return Served.of(
            device_id=device.id,
            serial=device.serial,
            desired=desired.body,
            etag=desired.etag,
            reported=reported_state.last_reported_state(device),
            valid_until=desired.valid_until,
            max_age_s=max_age_s,
        )


async def _current(request: Request, key: SigningKey, token: str, digest: str) -> Served:
    """The device's twin: kept in memory (twin_cache.py) or read again, and then kept."""
    cache: TwinCache = request.app.state.twin_cache
    served = cache.lookup(digest)
    if served is not None:
        cache.seen(served.device_id)
        return served
    hub = cache.hub
    known = cache.device_of(digest)  # the device's stamp before the read, when known
    stamp = hub.stamp(known) if known is not None else None
    generation = hub.generation
    served = await run_in_threadpool(
        _read, request.app.state.sessions, key, token, max_age_s=cache.max_age_s
    )
    if served.device_id != known:  # without a stamp from before: any notification since
        stamp = hub.stamp(served.device_id) if hub.generation == generation else None
    cache.seen(served.device_id, stamped=True)
    return cache.keep(digest, served, stamp=stamp)


def _matches(if_none_match: str | None, etag: str) -> bool:
    if if_none_match is None:
        return False
    tags = {tag.strip().removeprefix("W/") for tag in if_none_match.split(",")}
    return etag in tags or "*" in tags


def _twin(served: Served) -> Response:
    return Response(
        served.body(), media_type="application/json", headers={"ETag": served.etag} | _NO_CACHE
    )


def _not_modified(etag: str) -> Response:
    return Response(status_code=304, headers={"ETag": etag} | _NO_CACHE)


#: ``?wait=``, read without FastAPI's parameter machinery (deps.device_token_of says why).
_WAIT = TypeAdapter(
    Annotated[
        float,
        Field(
            ge=0,
            le=60,
            description="With If-None-Match: hold the request up to this many seconds until "
            "the desired state changes (then 304).",
        ),
    ]
)
_PARAMETERS = [
    {
        "name": "wait",
        "in": "query",
        "required": False,
        "schema": _WAIT.json_schema() | {"default": 0, "title": "Wait"},
        "description": _WAIT.json_schema()["description"],
    },
    {
        "name": "if-none-match",
        "in": "header",
        "required": False,
        "schema": {"type": "string", "title": "If-None-Match"},
        "description": "The ETag of the desired state the device holds.",
    },
]

_ETAG = {
    "ETag": {
        "description": "The desired state's tag: send it back as If-None-Match (section 2).",
        "schema": {"type": "string"},
    }
}


def _wait_of(request: Request) -> float:
    """The request's ``?wait=`` in seconds (0 without), or 422 as FastAPI words it."""
    raw = request.query_params.get("wait")
    if raw is None:
        return 0.0
    try:
        return float(_WAIT.validate_python(raw))
    except ValidationError as exc:
        located = [{**e, "loc": ("query", "wait")} for e in exc.errors(include_url=False)]
        raise InvalidInputError(describe_validation_errors(located)) from None


@router.get(
    "/state",
    response_model=TwinOut,
    # The token and the parameters are read without dependencies (deps.device_token_of).
    openapi_extra={"security": [{DEVICE_SCHEME: []}], "parameters": _PARAMETERS},
    responses=with_headers(
        with_headers(
            documented(
                status_304="The desired state is still the one named by If-None-Match.",
                status_422="A wait that is not a number of seconds from 0 to 60.",
                status_429="Two requests of this device wait already; retry after Retry-After.",
            ),
            _ETAG,
            200,
            304,
        ),
        RETRY_AFTER,
        429,
    ),
)
async def get_state(request: Request) -> Response:
    """Return the device's twin: desired state (signed threshold document, trial), reported."""
    token = device_token_of(request)
    wait = _wait_of(request)
    if_none_match = request.headers.get("if-none-match")
    key: SigningKey = request.app.state.signing_key
    digest = token_digest(token)
    served = await _current(request, key, token, digest)
    etag = served.etag
    if not _matches(if_none_match, etag):
        return _twin(served)
    if wait == 0:
        return _not_modified(etag)
    hub: TwinHub = request.app.state.twin_hub
    device_id = served.device_id
    deadline = time.monotonic() + wait
    with hub.waiting(device_id, until=deadline), _watching(request) as gone:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return _not_modified(etag)
            if hub.stamp(device_id) == served.stamp:  # else a notification came meanwhile
                until_stale = served.expires_at - time.monotonic()
                waited = asyncio.ensure_future(
                    hub.wait(device_id, seen=served.stamp[1], timeout_s=min(remaining, until_stale))
                )
                await asyncio.wait((waited, gone), return_when=asyncio.FIRST_COMPLETED)
                if gone.done():
                    waited.cancel()
                    return _not_modified(etag)  # nobody reads it; the slot is free again
            served = await _current(request, key, token, digest)
            if served.etag != etag:
                return _twin(served)


@contextlib.contextmanager
def _watching(request: Request) -> Iterator[asyncio.Future[None]]:
    """A future done when the client of ``request`` goes away (its connection closed).

    A waiting request does nothing until its device is notified, its kept twin expires, its
    time is up or its client leaves: then its waiter slot is freed at once.
    """
    gone = asyncio.ensure_future(_disconnected(request))
    try:
        yield gone
    finally:
        gone.cancel()


async def _disconnected(request: Request) -> None:
    """Return once the server says the client disconnected (a GET has no body to read)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


@router.post(
    "/state/reported",
    responses=documented(status_422="Not a valid report (unknown field, NaN, bad hash, …)."),
)
def report_state(
    body: ReportIn,
    request: Request,
    background: BackgroundTasks,
    session: SessionDep,
    device: DeviceAuth,
) -> ReportOut:
    """Store the device's report of itself: applied document, recording trial, rejection."""
    stored = reported_state.record_reported_state(
        session, device_id=device.id, report=body.model_dump(mode="json")
    )
    background.add_task(_show_report, request.app.state.twin_cache, device.id, stored)
    return ReportOut.model_validate(stored)


async def _show_report(cache: TwinCache, device_id: int, stored: dict[str, Any]) -> None:
    """The twin kept in memory shows the report from now on (after the commit; on the loop)."""
    cache.reported(device_id, stored)
