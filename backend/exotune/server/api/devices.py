"""``/devices``: the device registry; admins register devices and rotate tokens, all list them.

What a device itself calls, with its token, is under ``/device``: api/ingest.py (chunk
uploads) and api/twin.py (its state and the signing key).
"""

from __future__ import annotations

from fastapi import APIRouter, status

from ..db.engine import after_commit
from ..db.models import DeviceRow
from ..deps import CurrentUser, RequireAdmin, SessionDep, SigningKeyDep, TwinHubDep
from ..schemas.devices import DeviceCreate, DeviceListItem, DeviceOut, DeviceWithToken
from ..services import devices, reported_state
from ..services.audit import actor_of
from . import MAX_PAGE, PageLimit, PageOffset, documented

router = APIRouter(prefix="/devices", tags=["devices"])


def _with_token(device: DeviceRow, token: str) -> DeviceWithToken:
    return DeviceWithToken.model_validate(
        DeviceOut.model_validate(device).model_dump() | {"token": token}
    )


@router.post(
    "", status_code=status.HTTP_201_CREATED, responses=documented(status_409="Serial taken.")
)
def create_device(body: DeviceCreate, session: SessionDep, admin: RequireAdmin) -> DeviceWithToken:
    """Register a device and return its token (shown this once only)."""
    device, token = devices.create_device(session, device_in=body, actor=actor_of(user=admin))
    return _with_token(device, token)


@router.get("")
def list_devices(
    session: SessionDep,
    _user: CurrentUser,
    key: SigningKeyDep,
    limit: PageLimit = MAX_PAGE,
    offset: PageOffset = 0,
) -> list[DeviceListItem]:
    """List devices with their desired and applied thresholds (never their tokens)."""
    found = reported_state.device_list(session, key=key, limit=limit, offset=offset)
    return [DeviceListItem.model_validate(d) for d in found]


@router.post("/{device_id}/rotate-token", responses=documented(status_404="No such device."))
def rotate_token(
    device_id: int,
    session: SessionDep,
    admin: RequireAdmin,
    hub: TwinHubDep,
) -> DeviceWithToken:
    """Give a device a new token; the old one stops working at once."""
    device, token = devices.rotate_token(session, device_id=device_id, actor=actor_of(user=admin))
    # The twin's kept answers know the old token: after the commit, they are dropped.
    after_commit(session, hub.notify, [device.id])
    return _with_token(device, token)
