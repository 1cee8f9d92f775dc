"""``/device``: what devices call with their own token; today, chunk ingestion."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response, status
from pydantic import ValidationError

from ..deps import DeviceAuth, SessionDep
from ..errors import AppError, InvalidInputError
from ..handlers import describe_validation_errors
from ..schemas.trials import ChunkIn, ChunkOut
from ..services import chunks, ingest
from . import documented

router = APIRouter(prefix="/device", tags=["device ingestion"])

JSON_TYPE = "application/json"
BINARY_TYPE = "application/octet-stream"

_BODY_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            JSON_TYPE: {"schema": ChunkIn.model_json_schema()},
            BINARY_TYPE: {
                "schema": {"type": "string", "format": "binary"},
                "description": "EXO1 little-endian layout, see docs/api.md.",
            },
        },
    }
}


async def raw_body(request: Request) -> tuple[str, bytes]:
    """The request's media type and body bytes (the size limit is the middleware's)."""
    media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    return media_type, await request.body()


def parse_chunk(media_type: str, body: bytes) -> chunks.ChunkData:
    """A chunk from a JSON or binary body, or a readable 415/422."""
    if media_type == BINARY_TYPE:
        return chunks.from_binary(body)
    if media_type != JSON_TYPE:
        raise AppError(
            f"This endpoint takes {JSON_TYPE} or {BINARY_TYPE}, "
            f"not {media_type or 'a body without Content-Type'}.",
            status_code=status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
        )
    try:
        return chunks.from_json(ChunkIn.model_validate_json(body))
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        if errors and errors[0]["type"] == "json_invalid":
            reason = (errors[0].get("ctx") or {}).get("error", "syntax error")
            raise InvalidInputError(f"The request body is not valid JSON ({reason}).") from None
        located = [{**e, "loc": ("body", *e["loc"])} for e in errors]
        raise InvalidInputError(describe_validation_errors(located)) from None


@router.put(
    "/trials/{trial_id}/chunks/{seq}",
    status_code=status.HTTP_201_CREATED,
    openapi_extra=_BODY_DOC,
    responses=documented(
        status_200="An identical re-send of a stored chunk.",
        status_403="The trial belongs to another device's session.",
        status_404="No such trial.",
        status_409="A different chunk is stored under this seq, or the trial is stopped.",
        status_415="Neither JSON nor the binary layout.",
        status_422="Bad payload: ragged, empty, non-finite, out of range, wrong rate.",
    ),
)
def put_chunk(
    trial_id: int,
    seq: int,
    body: Annotated[tuple[str, bytes], Depends(raw_body)],
    response: Response,
    session: SessionDep,
    device: DeviceAuth,
) -> ChunkOut:
    """Store one chunk of samples: 201 new, 200 identical re-send, 409 a different one."""
    chunk = parse_chunk(*body)
    row, created = ingest.store_chunk(
        session, device=device, trial_id=trial_id, seq=seq, chunk=chunk
    )
    if not created:
        response.status_code = status.HTTP_200_OK
    return ChunkOut.model_validate(row)
