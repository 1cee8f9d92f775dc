"""``/time``: the server clock, for NTP-style offset estimation by devices and browsers."""

from __future__ import annotations

import time
from datetime import UTC, datetime

from fastapi import APIRouter

from ..schemas.trials import TimeOut

router = APIRouter(tags=["clock"])


@router.get("/time")
def get_time() -> TimeOut:
    """Return the server time (UNIX seconds and ISO 8601); no login needed."""
    now = time.time()
    iso = datetime.fromtimestamp(now, UTC).isoformat().replace("+00:00", "Z")
    return TimeOut(server_time_s=now, iso=iso)
