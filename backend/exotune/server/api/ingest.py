"""``/device/trials/{id}/chunks/{seq}``: device chunk uploads (ingestion), with the device's token.

An upload is refused before anything is stored when the process has
``ingest_max_inflight`` uploads in hand (503), when the device sends faster than its
allowance (429) or when the database is momentarily busy (503); every refusal carries
``Retry-After`` (services/overload.py). The work of one upload — authenticate, parse,
store and commit — runs in one worker thread (services/ingest.py says why it owns its
transaction; services/chunk_store.py what a stored chunk must satisfy).
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, replace
from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response, status
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import State
from starlette.requests import HTTPConnection

from ...device.chunks import IN_FORCE_HEADER
from .. import authz, openapi_doc
from ..deps import DeviceCredentials  # authentication happens below, in the worker thread
from ..errors import AppError, InvalidInputError
from ..handlers import describe_validation_errors
from ..push.live import LiveHub
from ..schemas.trials import ChunkIn, ChunkOut, InForceIn
from ..services import chunk_store, chunks, ingest, live, overload
from ..services.chunks import EncodedChunk
from ..services.shadow import ShadowService
from ..settings import Settings
from . import RETRY_AFTER, PathInt, documented, with_headers

router = APIRouter(prefix="/device", tags=["device ingestion"])

JSON_TYPE = "application/json"
BINARY_TYPE = "application/octet-stream"

#: The body, read by :func:`raw_body` (not a FastAPI parameter), documented in either form,
#: and the header that says which set judged a binary body's samples.
_BODY_DOC = {
    "parameters": [
        {
            "name": IN_FORCE_HEADER,
            "in": "header",
            "required": False,
            "description": "With the binary body: which set judged its samples, as the JSON "
            "body's thresholds_in_force (JSON; ignored with the JSON body).",
            "schema": {
                "type": "string",
                "contentMediaType": JSON_TYPE,
                "contentSchema": openapi_doc.component(InForceIn),
            },
        }
    ],
    "requestBody": {
        "required": True,
        "content": {
            JSON_TYPE: {"schema": openapi_doc.component(ChunkIn)},
            BINARY_TYPE: {
                "schema": {
                    "type": "string",
                    "format": "binary",
                    "description": "EXO1 little-endian layout, see docs/api.md.",
                }
            },
        },
    },
}


async def raw_body(request: Request) -> tuple[str, bytes]:
    """The request's media type and body bytes (the size limit is the middleware's)."""
    media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    return media_type, await request.body()


def parse_chunk(
    media_type: str,
    body: bytes,
    in_force: str | bytes | None = None,
    *,
    model: type[ChunkIn] = ChunkIn,
) -> chunks.ChunkData:
    """A chunk from a JSON or binary body (``in_force``: the binary body's header), or 415/422.

    ``model``: the JSON body's schema (a stream's frame adds its trial and seq to it).
    """
    if media_type == BINARY_TYPE:
        parsed = chunks.from_binary(body)
        return (
            parsed if in_force is None else replace(parsed, thresholds_in_force=_in_force(in_force))
        )
    if media_type != JSON_TYPE:
        raise AppError(
            f"This endpoint takes {JSON_TYPE} or {BINARY_TYPE}, "
            f"not {media_type or 'a body without Content-Type'}.",
            status_code=status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
        )
    try:
        return chunks.from_json(model.model_validate_json(body))
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        if errors and errors[0]["type"] == "json_invalid":
            reason = (errors[0].get("ctx") or {}).get("error", "syntax error")
            raise InvalidInputError(f"The request body is not valid JSON ({reason}).") from None
        located = [{**e, "loc": ("body", *e["loc"])} for e in errors]
        raise InvalidInputError(describe_validation_errors(located)) from None


def _in_force(header: str | bytes) -> dict[str, object]:
    """The ``X-Exotune-Thresholds-In-Force`` header's JSON, checked like the JSON body's (422)."""
    try:
        return InForceIn.model_validate_json(header).model_dump()
    except ValidationError as exc:
        raise InvalidInputError(
            f"The {IN_FORCE_HEADER} header is not a thresholds_in_force object: "
            f"{exc.errors(include_url=False)[0]['msg']}."
        ) from None


@dataclass(frozen=True)
class Ingestion:
    """One app's chunk writer and overload limits."""

    writer: ingest.ChunkWriter
    inflight: overload.InflightLimit
    rate: overload.DeviceRateLimit
    #: The chunk stream's batches in hand at once (api/stream.py): they wait for one.
    stream_slots: asyncio.Semaphore

    @classmethod
    def of(cls, request: HTTPConnection) -> Ingestion:
        """The app's ingestion state, made with its first upload (on the event loop: no race).

        It belongs with the app (``app.state``) but needs nothing at start-up; made here, the
        router stays self-contained.
        """
        return cls.of_app(request.app.state)

    @classmethod
    def of_app(cls, state: State) -> Ingestion:
        """The ingestion state of the app whose ``app.state`` this is (made on first use).

        Made on the event loop, as by :meth:`of`: the MQTT ingestion (push/mqtt_chunks.py)
        takes it in the lifespan.
        """
        found: Ingestion | None = getattr(state, "ingestion", None)
        if found is None:
            settings: Settings = state.settings
            found = state.ingestion = cls(
                writer=ingest.ChunkWriter(state.engine, settings),
                inflight=overload.InflightLimit(settings.ingest_max_inflight),
                rate=overload.DeviceRateLimit(settings.ingest_max_chunks_per_s_per_device),
                stream_slots=asyncio.Semaphore(settings.ingest_max_inflight),
            )
        return found


def receive_chunk(
    ingestion: Ingestion,
    *,
    token: str,
    trial_id: int,
    seq: int,
    media_type: str,
    body: bytes,
    live_hub: LiveHub | None = None,
    in_force: str | None = None,
    shadow: ShadowService | None = None,
) -> tuple[chunk_store.StoredChunk, bool]:
    """Authenticate (401), check the rate (429), parse (415/422) and store one chunk.

    A new chunk (committed by now) goes to the trial's live watchers; the message is
    built here in the worker thread, and handing it to the hub does not wait. Then it goes
    to the shadow replay (services/shadow.py), which does not wait either.
    """
    device_id = ingestion.writer.authenticate(token)
    return receive_device_chunk(
        ingestion,
        device_id=device_id,
        trial_id=trial_id,
        seq=seq,
        media_type=media_type,
        body=body,
        live_hub=live_hub,
        in_force=in_force,
        shadow=shadow,
    )


def receive_device_chunk(
    ingestion: Ingestion,
    *,
    device_id: int,
    trial_id: int,
    seq: int,
    media_type: str,
    body: bytes,
    live_hub: LiveHub | None = None,
    in_force: str | None = None,
    shadow: ShadowService | None = None,
) -> tuple[chunk_store.StoredChunk, bool]:
    """:func:`receive_chunk` for a device authenticated already (over MQTT: by the broker).

    The rate (429), the body (415/422), the store and the fan-out are :func:`receive_chunk`'s.
    """
    ingestion.rate.take(device_id)
    encoded = ingest.encode(parse_chunk(media_type, body, in_force), seq=seq)
    stored, created = ingestion.writer.store(
        device_id=device_id, trial_id=trial_id, seq=seq, encoded=encoded
    )
    if created:
        announce(trial_id, seq, encoded, live_hub=live_hub, shadow=shadow)
    return stored, created


def announce(
    trial_id: int,
    seq: int,
    encoded: EncodedChunk,
    *,
    live_hub: LiveHub | None,
    shadow: ShadowService | None,
) -> None:
    """Hand a new (committed) chunk to the trial's live watchers and the shadow replay."""
    if live_hub is not None and live_hub.wants(trial_id):
        live_hub.publish(trial_id, live.chunk(trial_id=trial_id, seq=seq, data=encoded.chunk))
    if shadow is not None and live_hub is not None:
        shadow.submit(trial_id, seq, encoded.chunk, live_hub)


@router.put(
    "/trials/{trial_id}/chunks/{seq}",
    status_code=status.HTTP_201_CREATED,
    openapi_extra=_BODY_DOC,
    responses=with_headers(
        {200: {"description": "An identical re-send of a stored chunk.", "model": ChunkOut}}
        | documented(
            status_403="The trial belongs to another device's session.",
            status_404="No such trial.",
            status_409="A different chunk is stored under this seq, or the trial is stopped.",
            status_415="Neither JSON nor the binary layout.",
            status_422="Bad payload: ragged, empty, non-finite, out of range, wrong rate.",
            status_429="This device sends too fast; nothing stored, re-send after Retry-After.",
            status_503="The server or database is busy; nothing stored, re-send after Retry-After.",
            status_507="The server's disk is full; nothing stored, re-send after Retry-After.",
        ),
        RETRY_AFTER,
        429,
        503,
        507,
    ),
)
async def put_chunk(
    trial_id: PathInt,
    seq: PathInt,
    request: Request,
    body: Annotated[tuple[str, bytes], Depends(raw_body)],
    credentials: DeviceCredentials,
    response: Response,
) -> ChunkOut:
    """Store one chunk of samples: 201 new, 200 identical re-send, 409 a different one."""
    token = authz.require_device_token(None if credentials is None else credentials.credentials)
    ingestion = Ingestion.of(request)
    media_type, data = body
    with ingestion.inflight.slot():
        stored, created = await run_in_threadpool(
            receive_chunk,
            ingestion,
            token=token,
            trial_id=trial_id,
            seq=seq,
            media_type=media_type,
            body=data,
            live_hub=getattr(request.app.state, "live_hub", None),
            in_force=request.headers.get(IN_FORCE_HEADER),
            shadow=getattr(request.app.state, "shadow", None),
        )
    if created:
        request.app.state.metrics.chunk_stored(stored.n_samples)
    else:
        response.status_code = status.HTTP_200_OK
    return ChunkOut.model_validate(stored)
