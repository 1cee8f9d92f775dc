"""Following the device twin over REST: long-poll, the signing key, the reported state.

``GET /api/v1/device/state?wait=30`` with ``If-None-Match`` (``304``: no change, poll
again); the server down or refusing → back off (0.5 s doubling to 30 s, jitter) and go on
with what the device holds. See docs/device-channel.md, section 2.
"""

from __future__ import annotations

import random
import threading
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import httpx
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from .document import key_id, public_key_from_base64
from .uploader import backoff_s, retry_after_s

STATE_PATH = "/api/v1/device/state"
REPORTED_PATH = "/api/v1/device/state/reported"
SIGNING_KEY_PATH = "/api/v1/device/signing-key"


def iso(t_s: float) -> str:
    """UNIX seconds as UTC ISO 8601 with a ``Z``."""
    return datetime.fromtimestamp(t_s, UTC).isoformat().replace("+00:00", "Z")


def fetch_signing_key(http: httpx.Client) -> Ed25519PublicKey:
    """The server's public key from ``GET /device/signing-key`` (trust on first use)."""
    response = http.get(SIGNING_KEY_PATH)
    response.raise_for_status()
    body = response.json()
    key = public_key_from_base64(str(body["public_key"]))
    if body.get("key_id") not in (None, key_id(key)):
        raise ValueError(f"the server's key_id {body.get('key_id')!r} does not match its key")
    return key


def detail_of(response: httpx.Response) -> str:
    """The server's one-sentence ``detail``, or the status line."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and isinstance(body.get("detail"), str):
        return f"{response.status_code}: {body['detail']}"
    return f"{response.status_code} {response.reason_phrase}"


class TwinFollower:
    """Long-polls the twin and hands every ``desired`` it gets to ``on_desired``.

    ``on_status(None)`` after each successful exchange, ``on_status(problem)`` when the
    server could not be reached or refused (the follower keeps trying).
    """

    def __init__(
        self,
        http: httpx.Client,
        *,
        on_desired: Callable[[dict[str, Any], str], object],
        on_status: Callable[[str | None], object],
        wait_s: float = 30.0,
        rng: random.Random | None = None,
    ) -> None:
        self.http = http
        self.on_desired = on_desired
        self.on_status = on_status
        self.wait_s = wait_s
        self.rng = rng or random.Random()
        self.etag: str | None = None
        self._stop = threading.Event()
        self._failures = 0

    def stop(self) -> None:
        """Ask ``run`` to return (a held long-poll is abandoned when the client closes)."""
        self._stop.set()

    def poll_once(self) -> float:
        """One request; returns how long to wait before the next one."""
        headers, params = {}, {}
        if self.etag is not None:
            headers["If-None-Match"] = self.etag
            params["wait"] = f"{self.wait_s:g}"
        try:
            response = self.http.get(
                STATE_PATH, headers=headers, params=params, timeout=self.wait_s + 15.0
            )
        except httpx.HTTPError as exc:
            if self._stop.is_set():
                return 0.0  # the client was closed under a held long-poll
            return self._failed(f"server unreachable ({type(exc).__name__}: {exc})")
        if response.status_code == 304:
            self._ok()
            return 0.0
        if response.status_code == 200:
            try:
                body = response.json()
                desired = body["desired"]
                if not isinstance(desired, dict):
                    raise TypeError("'desired' is not an object")
            except (ValueError, KeyError, TypeError) as exc:
                return self._failed(f"the twin's answer is not readable ({exc})")
            self.etag = response.headers.get("ETag")
            self._ok()
            if not self._stop.is_set():
                self.on_desired(desired, "long-poll")
            return 0.0
        if response.status_code in (429, 503):
            self.on_status(f"twin busy ({detail_of(response)})")
            return retry_after_s(response, self.rng)
        return self._failed(f"the twin refused ({detail_of(response)})")

    def _ok(self) -> None:
        self._failures = 0
        self.on_status(None)

    def _failed(self, problem: str) -> float:
        self._failures += 1
        wait = backoff_s(self._failures, self.rng)
        self.on_status(f"{problem}; retrying in {wait:.1f} s")
        return wait

    def run(self) -> None:
        """Follow the twin until ``stop()``."""
        while not self._stop.is_set():
            wait = self.poll_once()
            if wait > 0:
                self._stop.wait(wait)
