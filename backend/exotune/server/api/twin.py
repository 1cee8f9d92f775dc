"""The device twin (docs/device-channel.md): ``/device/state`` and ``/device/signing-key``.

A device reads its desired state (``GET /device/state``), reports what it applied
(``POST /device/state/reported``) and fetches the key its documents are signed with
(``GET /device/signing-key``). Chunk uploads under the same ``/device`` prefix are
api/ingest.py's; the registry of devices (``/devices``) is api/devices.py's.

``GET /device/state`` is a long-poll. It does not use the request's database session:
it authenticates and reads in a worker thread, each time in its own short transaction,
and waits on the event loop in between, so a waiting request holds neither a database
connection nor a thread. It wakes when a route of this process commits a change for the
device (the TwinHub) and re-reads the database every ``RECHECK_S`` anyway, which catches
changes made by other processes and the command line.
"""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from .. import push
from ..db.engine import transaction
from ..deps import DeviceAuth, DeviceToken, SessionDep, SigningKeyDep, TwinHubDep
from ..schemas.twin import ReportIn, ReportOut, SigningKeyOut, TwinOut
from ..services import devices, reported_state, twin
from ..services.signing import SigningKey
from . import documented

router = APIRouter(prefix="/device", tags=["device twin"], lifespan=push.lifespan)

RECHECK_S = 1.0
_NO_CACHE = {"Cache-Control": "no-cache"}


@router.get("/signing-key")
def get_signing_key(key: SigningKeyDep) -> SigningKeyOut:
    """Return the public key that signs threshold documents (no login needed)."""
    return SigningKeyOut.model_validate(key.public_info())


def _first_look(
    factory: sessionmaker[Session], key: SigningKey, token: str
) -> tuple[int, dict[str, Any], str]:
    """Authenticate (401), note that the device was seen, and read its twin."""
    with transaction(factory) as session:
        device = devices.authenticate_device(session, token=token)
        reported_state.mark_seen(device)
        desired = twin.desired_state(session, device=device, key=key)
        return device.id, reported_state.twin_view(device, desired), desired.etag


def _look_again(
    factory: sessionmaker[Session], key: SigningKey, token: str
) -> tuple[dict[str, Any], str]:
    """Authenticate again (401 once the token was rotated) and read the device's twin again."""
    with transaction(factory) as session:
        device = devices.authenticate_device(session, token=token)
        desired = twin.desired_state(session, device=device, key=key)
        return reported_state.twin_view(device, desired), desired.etag


def _matches(if_none_match: str | None, etag: str) -> bool:
    if if_none_match is None:
        return False
    tags = {tag.strip().removeprefix("W/") for tag in if_none_match.split(",")}
    return etag in tags or "*" in tags


def _twin(view: dict[str, Any], etag: str) -> JSONResponse:
    return JSONResponse(view, headers={"ETag": etag} | _NO_CACHE)


def _not_modified(etag: str) -> Response:
    return Response(status_code=304, headers={"ETag": etag} | _NO_CACHE)


@router.get(
    "/state",
    response_model=TwinOut,
    responses=documented(
        status_304="The desired state is still the one named by If-None-Match.",
        status_429="Two requests of this device wait already; retry after Retry-After.",
    ),
)
async def get_state(
    request: Request,
    token: DeviceToken,
    key: SigningKeyDep,
    hub: TwinHubDep,
    wait: Annotated[
        float,
        Query(
            ge=0,
            le=60,
            description="With If-None-Match: hold the request up to this many seconds "
            "until the desired state changes (then 304).",
        ),
    ] = 0,
    if_none_match: Annotated[
        str | None, Header(description="The ETag of the desired state the device holds.")
    ] = None,
) -> Response:
    """Return the device's twin: desired state (signed threshold document, trial), reported."""
    factory = request.app.state.sessions
    generation = hub.generation
    device_id, view, etag = await run_in_threadpool(_first_look, factory, key, token)
    if not _matches(if_none_match, etag):
        return _twin(view, etag)
    if wait == 0:
        return _not_modified(etag)
    deadline = time.monotonic() + wait
    # A notification that came while we read may be for this device: then look again at once.
    seen = hub.version(device_id) if hub.generation == generation else -1
    with hub.waiting(device_id, until=deadline):
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return _not_modified(etag)
            await hub.wait(device_id, seen=seen, timeout_s=min(RECHECK_S, remaining))
            if await request.is_disconnected():
                return _not_modified(etag)  # nobody reads it; the slot is free again
            seen = hub.version(device_id)
            view, current = await run_in_threadpool(_look_again, factory, key, token)
            if current != etag:
                return _twin(view, current)


@router.post(
    "/state/reported",
    responses=documented(status_422="Not a valid report (unknown field, NaN, bad hash, …)."),
)
def report_state(body: ReportIn, session: SessionDep, device: DeviceAuth) -> ReportOut:
    """Store the device's report of itself: applied document, recording trial, rejection."""
    stored = reported_state.record_reported_state(
        session, device_id=device.id, report=body.model_dump(mode="json")
    )
    return ReportOut.model_validate(stored)
