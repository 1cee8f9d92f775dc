"""Forwarded client addresses are believed only from EXOTUNE_TRUSTED_PROXIES (issue 17 #7).

A client that sends its own ``X-Forwarded-For`` must not escape the per-address login limit
or write a false address into the audit log. In-process (httpx's ASGI transport, peer
127.0.0.1) for the app's rule, and through a real ``exotune serve`` for the server's: uvicorn
alone would trust forwarding headers from 127.0.0.1.
"""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from pydantic import ValidationError
from sqlalchemy import select

from exotune.server.db.models import AuditEventRow
from exotune.server.settings import Settings

from .helpers import API, serving
from .test_live_server import _env, _free_port, running_server


def _login_form(i: int) -> dict[str, str]:
    return {"username": f"spray{i}@clinic.example", "password": "guess-guess"}


async def _spray(client: httpx.AsyncClient, n: int, *, forwarded: bool) -> list[int]:
    """``n`` failed logins of ``n`` accounts, each claiming another address when ``forwarded``."""
    codes = []
    for i in range(n):
        headers = {"X-Forwarded-For": f"203.0.113.{i + 1}"} if forwarded else {}
        response = await client.post(f"{API}/auth/token", data=_login_form(i), headers=headers)
        codes.append(response.status_code)
    return codes


@pytest.mark.anyio
async def test_a_clients_own_forwarded_for_is_ignored_without_trusted_proxies(
    settings: Settings,
) -> None:
    limited = settings.model_copy(update={"login_max_failures_per_client": 3})
    async with serving(limited) as api:
        codes = await _spray(api.client, 5, forwarded=True)
        with api.db() as s:
            clients = {e.after["client"] for e in s.scalars(select(AuditEventRow)).all()}
    assert codes == [401, 401, 401, 429, 429]  # a forged address per attempt does not help
    assert clients == {"127.0.0.1"}  # the audit log holds the peer, not the claimed addresses


@pytest.mark.anyio
async def test_a_trusted_proxys_forwarded_for_is_the_client(settings: Settings) -> None:
    trusting = settings.model_copy(
        update={"login_max_failures_per_client": 3, "trusted_proxies": "10.0.0.0/8, 127.0.0.1"}
    )
    async with serving(trusting) as api:
        codes = await _spray(api.client, 5, forwarded=True)
        with api.db() as s:
            clients = {e.after["client"] for e in s.scalars(select(AuditEventRow)).all()}
    assert codes == [401] * 5  # five clients behind the proxy, one failure each
    assert clients == {f"203.0.113.{i}" for i in range(1, 6)}


@pytest.mark.anyio
async def test_a_proxy_not_named_is_not_trusted(settings: Settings) -> None:
    other = settings.model_copy(
        update={"login_max_failures_per_client": 3, "trusted_proxies": "10.9.9.9"}
    )
    async with serving(other) as api:
        codes = await _spray(api.client, 4, forwarded=True)
    assert codes == [401, 401, 401, 429]


@pytest.mark.parametrize("value", ["*", "everyone", "10.0.0.0/33", "127.0.0.1, *"])
def test_a_wildcard_or_garbage_is_refused_with_a_sentence(value: str) -> None:
    with pytest.raises(ValidationError, match="EXOTUNE_TRUSTED_PROXIES"):
        Settings(trusted_proxies=value)


@pytest.mark.parametrize(
    ("trusted", "codes"),
    [
        # uvicorn's own default trusts 127.0.0.1's headers; `exotune serve` turns that off.
        (None, [401, 401, 429]),
        ("127.0.0.1", [401, 401, 401]),  # a configured proxy is believed
    ],
    ids=["ignored-from-localhost", "believed-from-a-configured-proxy"],
)
def test_exotune_serve_believes_forwarded_for_only_from_configured_proxies(
    tmp_path: Path, trusted: str | None, codes: list[int]
) -> None:
    env = _env(Settings(data_dir=tmp_path / "data"), _free_port())
    env["EXOTUNE_LOGIN_MAX_FAILURES_PER_CLIENT"] = "2"
    if trusted is not None:
        env["EXOTUNE_TRUSTED_PROXIES"] = trusted
    with running_server(env) as (client, _output):
        got = [
            client.post(
                f"{API}/auth/token",
                data=_login_form(i),
                headers={"X-Forwarded-For": f"198.51.100.{i + 1}"},
            ).status_code
            for i in range(3)
        ]
    assert got == codes
