"""The device twin (docs/device-channel.md, sections 1 and 2): signed documents, long-poll,
reported state, the device list, MQTT push and the signing key.

MQTT tests use a real broker at 127.0.0.1:1883; they are required (not skipped) when
EXOTUNE_REQUIRE_MQTT=1, which .ci/run sets.
"""

from __future__ import annotations

import asyncio
import base64
import copy
import json
import os
import queue
import socket
import stat
import threading
import time
import uuid
from dataclasses import dataclass, replace
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx
import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from sqlalchemy import select

from exotune.core.types import ThresholdSet, Transition
from exotune.device import document
from exotune.device.applier import OfferStatus, ThresholdApplier
from exotune.server.db.base import utcnow
from exotune.server.db.models import AuditEventRow, DeviceRow, ThresholdSetRow, VisitSessionRow
from exotune.server.services import signing
from exotune.server.services.sessions import end_session
from exotune.server.services.set_verdicts import UNPROVEN
from exotune.server.settings import Settings

from .conftest import MQTT_HOST, MQTT_PORT
from .factories import PASSWORD, make_device, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging, bearer, serving, statements

pytestmark = pytest.mark.anyio


@dataclass
class World:
    """A clinician, a subject and a device of the same exoskeleton model."""

    clinician: dict[str, str]
    clinician_email: str
    device: dict[str, str]
    device_id: int
    serial: str
    subject_id: int


def _world(api: Api, *, serial: str | None = None, subject_model: str = "ewalk") -> World:
    with api.db() as s:
        user = make_user(s, role="clinician")
        headers = bearer(make_token(s, user))
        subject = make_subject(s, exo_model=subject_model)
        device, token = make_device(s, serial=serial, exo_model="ewalk")
        return World(headers, user.email, bearer(token), device.id, device.serial, subject.id)


async def _open_session(api: Api, w: World) -> int:
    response = await api.client.post(
        f"{API}/sessions",
        json={"subject_id": w.subject_id, "device_id": w.device_id},
        headers=w.clinician,
    )
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


async def _propose(api: Api, w: World, **thresholds: float) -> dict[str, Any]:
    response = await api.client.post(
        f"{API}/subjects/{w.subject_id}/threshold-sets",
        json={"thresholds": {name.replace("_", "-"): v for name, v in thresholds.items()}},
        headers=w.clinician,
    )
    assert response.status_code == 201, response.text
    return dict(response.json())


async def _approve(api: Api, w: World, set_id: int) -> dict[str, Any]:
    listed = await api.client.get(
        f"{API}/subjects/{w.subject_id}/threshold-sets", headers=w.clinician
    )
    (view,) = [v for v in listed.json() if v["id"] == set_id]
    response = await api.client.post(
        f"{API}/threshold-sets/{set_id}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"} | acknowledging(view),
        headers=w.clinician | {"If-Match": listed.headers["ETag"]},
    )
    assert response.status_code == 200, response.text
    return dict(response.json())


async def _state(api: Api, w: World, *, etag: str | None = None, wait: int = 0) -> httpx.Response:
    headers = w.device | ({"If-None-Match": etag} if etag else {})
    return await api.client.get(
        f"{API}/device/state", params={"wait": wait}, headers=headers, timeout=90
    )


async def _public_key(api: Api) -> Any:
    response = await api.client.get(f"{API}/device/signing-key")
    assert response.status_code == 200
    return document.public_key_from_base64(response.json()["public_key"])


def _canonical(value: Any) -> bytes:
    return json.dumps(value, sort_keys=True, separators=(",", ":")).encode()


def _audits(api: Api, action: str) -> list[AuditEventRow]:
    with api.db() as s:
        return list(s.scalars(select(AuditEventRow).where(AuditEventRow.action == action)))


async def test_twin_follows_sessions_approvals_and_trials(api: Api) -> None:
    w = _world(api)
    hub = api.app.state.twin_hub
    await api.app.state.twin_watch.stop()  # the routes' own notifications, alone
    notified = [hub.version(w.device_id)]

    def woken() -> bool:  # the last change notified the device's waiters (not the audit watch)
        notified.append(hub.version(w.device_id))
        return notified[-1] == notified[-2] + 1

    empty = await _state(api, w)
    assert empty.status_code == 200
    assert empty.json()["device_serial"] == w.serial
    assert empty.json()["desired"] == {
        "threshold_set": None,
        "session_id": None,
        "active_trial": None,
    }
    assert empty.json()["reported"] is None
    assert empty.json()["server_time"].endswith("Z")

    first = await _propose(api, w, W_SD=9.0)
    session_id = await _open_session(api, w)
    assert woken()
    proposed_only = (await _state(api, w)).json()["desired"]
    defaults = proposed_only.pop("threshold_set")  # nothing approved: the signed defaults
    assert proposed_only == {"session_id": session_id, "active_trial": None}
    held = document.verify(
        defaults, public_key=await _public_key(api), device_serial=w.serial, exo_model="ewalk"
    )
    assert (held.version, defaults["threshold_set_id"]) == (document.DEFAULTS_VERSION, None)
    assert held.thresholds == ThresholdSet.default("ewalk")
    assert (defaults["approved_by"], defaults["approved_at"]) == (None, None)

    await _approve(api, w, first["id"])
    assert woken()
    got = await _state(api, w)
    doc = got.json()["desired"]["threshold_set"]
    accepted = document.verify(
        doc, public_key=await _public_key(api), device_serial=w.serial, exo_model="ewalk"
    )
    assert accepted.version == doc["version"] == 1
    assert doc["threshold_set_id"] == first["id"]
    assert doc["thresholds"]["W-SD"] == 9.0
    assert {k: doc[k] for k in ("exo_model", "thresholds", "thr_band_deg", "detector")} == (
        first["thresholds"]
    )
    assert doc["approved_by"] == w.clinician_email
    # Judged on no trial (the subject has none labelled): signed as unproven (issue 16).
    assert doc["meaning"] == f"approved for use; approved despite: {UNPROVEN}"
    with api.db() as s:
        started = s.get(VisitSessionRow, session_id).started_at  # type: ignore[union-attr]
        approved = s.get(ThresholdSetRow, first["id"]).decided_at  # type: ignore[union-attr]
    assert approved is not None
    assert doc["approved_at"] == approved.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    assert doc["issued_at"] == max(approved, started).strftime("%Y-%m-%dT%H:%M:%S.%fZ")

    # Deterministic: the same state gives the same ETag and the same bytes; 304 when held.
    again = await _state(api, w)
    assert again.headers["ETag"] == got.headers["ETag"]
    assert _canonical(again.json()["desired"]) == _canonical(got.json()["desired"])
    assert (await _state(api, w, etag=got.headers["ETag"])).status_code == 304
    assert (await _state(api, w, etag="W/" + got.headers["ETag"])).status_code == 304
    assert (await _state(api, w, etag='"stale"')).status_code == 200

    # A newer proposal is not served; approving it supersedes version 1.
    second = await _propose(api, w, W_SD=10.0)
    assert (await _state(api, w)).json()["desired"]["threshold_set"]["version"] == 1
    await _approve(api, w, second["id"])
    assert woken()
    newer = await _state(api, w)
    assert newer.headers["ETag"] != got.headers["ETag"]
    assert newer.json()["desired"]["threshold_set"]["version"] == 2
    assert newer.json()["desired"]["threshold_set"]["thresholds"]["W-SD"] == 10.0

    trial = await api.client.post(f"{API}/sessions/{session_id}/trials", headers=w.clinician)
    assert woken()
    active = (await _state(api, w)).json()["desired"]["active_trial"]
    assert active == {"id": trial.json()["id"], "session_id": session_id, "number": 1}
    await api.client.post(f"{API}/trials/{trial.json()['id']}/stop", headers=w.clinician)
    assert woken()
    assert (await _state(api, w)).json()["desired"]["active_trial"] is None

    # The document names the subject: renaming it re-issues the same set.
    renamed = await api.client.patch(
        f"{API}/subjects/{w.subject_id}", json={"code": f"R-{w.serial}"}, headers=w.clinician
    )
    assert renamed.status_code == 200
    assert woken()
    reissued = (await _state(api, w)).json()["desired"]["threshold_set"]
    assert (reissued["subject_code"], reissued["version"]) == (f"R-{w.serial}", 2)

    # Another device sees its own (empty) twin, not this one.
    with api.db() as s:
        _other, other_token = make_device(s)
    other = await api.client.get(f"{API}/device/state", headers=bearer(other_token))
    assert other.json()["desired"]["threshold_set"] is None

    ended = await api.client.post(f"{API}/sessions/{session_id}/end", headers=w.clinician)
    assert ended.status_code == 200
    assert woken()
    assert (await _state(api, w)).json()["desired"] == {
        "threshold_set": None,
        "session_id": None,
        "active_trial": None,
    }


def _tampered(value: Any) -> Any:
    if isinstance(value, bool):
        return not value
    if isinstance(value, int | float):
        return value + 1
    if isinstance(value, str):
        return value + "x"
    if isinstance(value, list):
        return [_tampered(value[0]), *value[1:]]
    if isinstance(value, dict):
        key = sorted(value)[0]
        return value | {key: _tampered(value[key]) if value[key] is not None else 1.0}
    raise AssertionError(f"no tampering for {value!r}")


async def test_tampering_with_any_field_breaks_the_document(api: Api) -> None:
    w = _world(api)
    await _open_session(api, w)
    await _approve(api, w, (await _propose(api, w, W_S=21.0))["id"])
    doc = (await _state(api, w)).json()["desired"]["threshold_set"]
    key = await _public_key(api)
    document.verify(doc, public_key=key, device_serial=w.serial, exo_model="ewalk")
    assert set(doc) == {*document.FIELDS, document.SUBJECT_ID, "signature"}
    for name in doc:
        if name == "signature":
            raw = bytearray(base64.b64decode(doc["signature"]))
            raw[0] ^= 1
            altered = base64.b64encode(bytes(raw)).decode()
        else:
            altered = _tampered(doc[name])
        changed = copy.deepcopy(doc) | {name: altered}
        with pytest.raises(document.DocumentRejected):
            document.verify(changed, public_key=key, device_serial=w.serial, exo_model="ewalk")
    nested = copy.deepcopy(doc)
    nested["thresholds"]["SD-W"] += 0.01
    with pytest.raises(document.DocumentRejected, match="signature"):
        document.verify(nested, public_key=key, device_serial=w.serial, exo_model="ewalk")
    stripped = {k: v for k, v in doc.items() if k != document.SUBJECT_ID}  # signed: not removable
    with pytest.raises(document.DocumentRejected, match="signature"):
        document.verify(stripped, public_key=key, device_serial=w.serial, exo_model="ewalk")


async def test_sets_outside_omega_or_for_another_model_are_never_signed(api: Api) -> None:
    w = _world(api)
    set_row = await _propose(api, w, W_S=21.0)
    await _open_session(api, w)
    await _approve(api, w, set_row["id"])
    with api.db() as s:  # as if Ω had narrowed since, or the row had been edited
        row = s.get(ThresholdSetRow, set_row["id"])
        assert row is not None
        row.document = row.document | {"thresholds": row.document["thresholds"] | {"W-S": 500.0}}
    for _ in range(2):  # the exoskeleton's defaults are served instead
        served = (await _state(api, w)).json()["desired"]["threshold_set"]
        assert (served["version"], served["threshold_set_id"]) == (0, None)
        assert served["thresholds"] == ThresholdSet.default("ewalk").to_dict()["thresholds"]
    refused = _audits(api, "threshold_set.signing_refused")
    assert len(refused) == 1  # audited once, not per poll
    assert refused[0].after is not None
    assert "W-S = 500.0 is outside" in refused[0].after["reason"]

    other = _world(api, subject_model="autonomyo")  # an autonomyo subject on an ewalk device
    await _open_session(api, other)
    await _approve(api, other, (await _propose(api, other, W_S=20.0))["id"])
    assert (await _state(api, other)).json()["desired"]["threshold_set"]["version"] == 0
    last = _audits(api, "threshold_set.signing_refused")[-1].after
    assert last is not None
    assert "'autonomyo' exoskeleton" in last["reason"]


async def test_a_device_given_to_a_subject_without_an_approved_set_drops_the_previous_set(
    api: Api,
) -> None:
    """Issue 17 #6: a new session's subject gets its own set or the defaults, never the last one.

    The server's documents go through the device's own applier (ordering, last-known-good).
    """
    a = _world(api)
    await _open_session(api, a)
    await _approve(api, a, (await _propose(api, a, W_S=21.0, SD_W=8.0))["id"])
    key = await _public_key(api)
    applier = ThresholdApplier(
        device_serial=a.serial,
        exo_model="ewalk",
        public_key=key,
        sample_rate_hz=100.0,
        grf_reference=700.0,
    )
    tuned = (await _state(api, a)).json()["desired"]
    assert applier.offer(tuned["threshold_set"]).status is OfferStatus.PENDING
    assert applier.apply_if_idle() is not None  # no samples yet: idle, applied at once
    assert applier.thresholds[Transition.W_S] == 21.0

    ended = await api.client.post(f"{API}/sessions/{tuned['session_id']}/end", headers=a.clinician)
    assert ended.status_code == 200
    with api.db() as s:  # another subject, with nothing approved, on the same device
        b_subject = make_subject(s, exo_model="ewalk")
    b = World(a.clinician, a.clinician_email, a.device, a.device_id, a.serial, b_subject.id)
    await _open_session(api, b)
    desired = (await _state(api, b)).json()["desired"]["threshold_set"]
    assert desired["subject_code"] != tuned["threshold_set"]["subject_code"]
    assert applier.offer(desired).status is OfferStatus.PENDING
    assert applier.apply_if_idle() is not None
    assert applier.thresholds.values == ThresholdSet.default("ewalk").values
    report = {
        "applied_version": 0,
        "applied_document_hash": document.document_hash(desired),
        "firmware": "fw 1",
    }
    reported = await api.client.post(f"{API}/device/state/reported", json=report, headers=b.device)
    assert reported.status_code == 200, reported.text
    listed = await api.client.get(f"{API}/devices", headers=b.clinician)
    mine = next(d for d in listed.json() if d["serial"] == b.serial)
    assert (mine["desired_version"], mine["applied_version"], mine["in_sync"]) == (0, 0, True)
    # The previous subject's document, replayed (a retained MQTT message), is refused.
    replayed = applier.offer(tuned["threshold_set"])
    assert replayed.status is OfferStatus.REJECTED
    assert "replay" in (replayed.reason or "")
    # Approving B's own set replaces the defaults.
    await _approve(api, b, (await _propose(api, b, W_SD=9.5))["id"])
    own = (await _state(api, b)).json()["desired"]["threshold_set"]
    assert (own["version"], applier.offer(own).status) == (1, OfferStatus.PENDING)
    assert applier.apply_if_idle() is not None


async def test_renaming_the_subject_during_a_session_reissues_a_document_the_device_takes(
    api: Api,
) -> None:
    """Review finding F6: the device orders another code's document by ``issued_at``; the
    renamed subject's document was issued at the approval, so the device refused it as a
    replay and kept the old code's copy. Issued at the rename, it is taken (both the
    approved set and the defaults), and the old code's copy is then refused as a replay."""
    w = _world(api)
    await _open_session(api, w)
    applier = ThresholdApplier(
        device_serial=w.serial,
        exo_model="ewalk",
        public_key=await _public_key(api),
        sample_rate_hz=100.0,
        grf_reference=700.0,
    )
    defaults = (await _state(api, w)).json()["desired"]["threshold_set"]
    for step in ("defaults", "approved"):
        if step == "approved":
            await _approve(api, w, (await _propose(api, w, W_S=21.0))["id"])
        held = (await _state(api, w)).json()["desired"]["threshold_set"]
        assert applier.offer(held).status is OfferStatus.PENDING, step
        assert applier.apply_if_idle() is not None
        code = f"{step[:3].upper()}-{w.serial}"
        renamed = await api.client.patch(
            f"{API}/subjects/{w.subject_id}", json={"code": code}, headers=w.clinician
        )
        assert renamed.status_code == 200, renamed.text
        reissued = (await _state(api, w)).json()["desired"]["threshold_set"]
        assert (reissued["subject_code"], reissued["version"]) == (code, held["version"])
        assert reissued["issued_at"] > held["issued_at"]
        offered = applier.offer(reissued)
        assert offered.status is OfferStatus.PENDING, (step, offered.reason)
        assert applier.pending is None  # same thresholds: in force at once
        assert applier.applied is not None
        assert applier.applied.document["subject_code"] == code
        assert applier.offer(held).status is OfferStatus.REJECTED  # the old code's copy
    assert applier.thresholds[Transition.W_S] == 21.0
    assert defaults["version"] == document.DEFAULTS_VERSION


async def test_detector_settings_outside_their_envelope_are_refused_at_propose(
    api: Api,
) -> None:
    w = _world(api)
    doc = ThresholdSet.default("ewalk").to_dict()
    doc["detector"]["icf2_max_mhf_age_s"] = 15.0  # an MHF of any age again
    response = await api.client.post(
        f"{API}/subjects/{w.subject_id}/threshold-sets", json=doc, headers=w.clinician
    )
    assert response.status_code == 422, response.text
    assert "icf2_max_mhf_age_s must lie in [0.5, 2] s" in response.json()["detail"]


async def test_a_band_or_detector_without_exo_model_is_refused_not_dropped(api: Api) -> None:
    """Issue 17 #5: without exo_model, thr_band_deg and detector were dropped (201, defaults)."""
    w = _world(api)
    url = f"{API}/subjects/{w.subject_id}/threshold-sets"
    for extra in ({"thr_band_deg": [60.0, 70.0]}, {"detector": {"mhf_refractory_s": 0.3}}):
        body = {"thresholds": {"W-S": 21.0}} | extra
        response = await api.client.post(url, json=body, headers=w.clinician)
        assert response.status_code == 422, response.text
        assert "belong to a full threshold document" in response.json()["detail"]
    listed = await api.client.get(url, headers=w.clinician)
    assert listed.json() == []  # nothing stored


async def test_a_set_stored_before_the_mhf_age_bound_is_signed_with_the_default(
    api: Api,
) -> None:
    w = _world(api)
    set_row = await _propose(api, w, W_SD=9.0)
    await _open_session(api, w)
    await _approve(api, w, set_row["id"])
    with api.db() as s:  # a row written before icf2_max_mhf_age_s existed
        row = s.get(ThresholdSetRow, set_row["id"])
        assert row is not None
        detector = dict(row.document["detector"])
        del detector["icf2_max_mhf_age_s"]
        row.document = row.document | {"detector": detector}
    doc = (await _state(api, w)).json()["desired"]["threshold_set"]
    assert doc is not None
    assert doc["detector"]["icf2_max_mhf_age_s"] == 1.0
    accepted = document.verify(
        doc, public_key=await _public_key(api), device_serial=w.serial, exo_model="ewalk"
    )
    assert accepted.thresholds.detector.icf2_max_mhf_age_s == 1.0
    assert _audits(api, "threshold_set.signing_refused") == []


async def test_long_poll_wakes_on_an_approval_and_times_out_with_304(api: Api) -> None:
    w = _world(api)
    await _open_session(api, w)
    held = (await _state(api, w)).headers["ETag"]

    started = time.monotonic()
    unchanged = await _state(api, w, etag=held, wait=1)
    assert unchanged.status_code == 304
    assert unchanged.headers["ETag"] == held
    assert 1.0 <= time.monotonic() - started < 4

    proposed = await _propose(api, w, W_SD=8.0)
    waiting = asyncio.create_task(_state(api, w, etag=held, wait=30))
    await asyncio.sleep(0.2)
    assert not waiting.done()
    hub = api.app.state.twin_hub
    await api.app.state.twin_watch.stop()  # woken by the approval's route, not the audit watch
    notified = hub.version(w.device_id)
    approved_at = time.monotonic()
    await _approve(api, w, proposed["id"])
    assert hub.version(w.device_id) == notified + 1
    woken = await waiting
    assert time.monotonic() - approved_at < 5  # ~immediately; latency is for benchmarks
    assert woken.status_code == 200
    assert woken.headers["ETag"] != held
    assert woken.json()["desired"]["threshold_set"]["version"] == 1


async def test_long_poll_sees_a_change_made_by_another_process(api: Api) -> None:
    w = _world(api)
    session_id = await _open_session(api, w)
    held = (await _state(api, w)).headers["ETag"]
    waiting = asyncio.create_task(_state(api, w, etag=held, wait=30))
    await asyncio.sleep(0.2)

    def end_directly() -> None:  # no route, no notification: like the CLI or another worker
        with api.db() as s:
            end_session(s, session_id=session_id, actor="cli:test")  # audited, as every change

    changed_at = time.monotonic()
    await asyncio.to_thread(end_directly)
    woken = await waiting
    assert time.monotonic() - changed_at < 5  # the audit watch, each second
    assert woken.status_code == 200
    assert woken.json()["desired"]["session_id"] is None


async def test_an_unchanged_twin_is_answered_without_the_database(api: Api) -> None:
    await api.app.state.twin_watch.stop()  # its first look makes every device read again
    w = _world(api)
    await _open_session(api, w)
    first = await _state(api, w)
    held = first.headers["ETag"]
    with statements(api) as queries:
        for _ in range(5):
            assert (await _state(api, w, etag=held)).status_code == 304
        again = await _state(api, w)
    assert queries == []  # neither the token nor the twin was read again
    assert again.status_code == 200
    assert again.headers["ETag"] == held
    body, before = again.json(), first.json()
    assert body.pop("server_time") >= before.pop("server_time")  # the time is the answer's
    assert body == before


async def test_a_change_outside_the_audit_log_is_served_within_the_cache_age(api: Api) -> None:
    w = _world(api)
    session_id = await _open_session(api, w)
    api.app.state.twin_cache.max_age_s = 0.5  # what is read from now on is kept 0.5 s
    held = (await _state(api, w)).headers["ETag"]
    waiting = asyncio.create_task(_state(api, w, etag=held, wait=30))
    await asyncio.sleep(0.2)

    def end_behind_the_audit_log() -> None:  # a raw edit: nothing notifies, nothing audits
        with api.db() as s:
            visit = s.get(VisitSessionRow, session_id)
            assert visit is not None
            visit.ended_at = utcnow()

    await asyncio.to_thread(end_behind_the_audit_log)
    woken = await asyncio.wait_for(waiting, timeout=10)
    assert woken.status_code == 200
    assert woken.json()["desired"]["session_id"] is None


async def test_a_rotated_token_is_refused_although_its_twin_was_kept(api: Api) -> None:
    w = _world(api)
    await _open_session(api, w)
    held = (await _state(api, w)).headers["ETag"]
    waiting = asyncio.create_task(_state(api, w, etag=held, wait=30))
    await asyncio.sleep(0.2)
    with api.db() as s:
        admin = bearer(make_token(s, make_user(s, role="admin")))
    rotated = await api.client.post(f"{API}/devices/{w.device_id}/rotate-token", headers=admin)
    assert rotated.status_code == 200, rotated.text
    assert (await asyncio.wait_for(waiting, timeout=10)).status_code == 401
    assert (await _state(api, w, etag=held)).status_code == 401
    fresh = replace(w, device=bearer(rotated.json()["token"]))
    assert (await _state(api, fresh, etag=held)).status_code == 304


async def test_a_report_shows_in_the_kept_twin(api: Api) -> None:
    w = _world(api)
    await _open_session(api, w)
    assert (await _state(api, w)).json()["reported"] is None
    report = {"firmware": "test 1.0", "battery_pct": 71.0}
    sent = await api.client.post(f"{API}/device/state/reported", json=report, headers=w.device)
    assert sent.status_code == 200, sent.text
    shown = (await _state(api, w)).json()["reported"]
    assert shown is not None
    assert shown["battery_pct"] == 71.0


async def test_a_third_waiting_request_of_a_device_gets_429(api: Api) -> None:
    w = _world(api)
    session_id = await _open_session(api, w)
    held = (await _state(api, w)).headers["ETag"]
    waiters = [asyncio.create_task(_state(api, w, etag=held, wait=30)) for _ in range(2)]
    hub = api.app.state.twin_hub
    for _ in range(100):
        if hub.waiters(w.device_id) == 2:
            break
        await asyncio.sleep(0.02)
    assert hub.waiters(w.device_id) == 2
    third = await _state(api, w, etag=held, wait=30)
    assert third.status_code == 429
    assert 1 <= int(third.headers["Retry-After"]) <= 30
    assert "2 waiting requests" in third.json()["detail"]
    # Not waiting (no wait) is never limited.
    assert (await _state(api, w, etag=held)).status_code == 304
    await api.client.post(f"{API}/sessions/{session_id}/trials", headers=w.clinician)
    for woken in await asyncio.gather(*waiters):
        assert woken.status_code == 200
        assert woken.json()["desired"]["active_trial"]["number"] == 1
    assert hub.waiters(w.device_id) == 0


async def _devices(api: Api, w: World) -> dict[str, Any]:
    listed = await api.client.get(f"{API}/devices", headers=w.clinician)
    assert listed.status_code == 200
    return next(d for d in listed.json() if d["serial"] == w.serial)


async def test_reported_state_is_stored_listed_and_audited(api: Api) -> None:
    w = _world(api)
    session_id = await _open_session(api, w)
    await _approve(api, w, (await _propose(api, w, W_S=22.0))["id"])
    doc = (await _state(api, w)).json()["desired"]["threshold_set"]
    before = await _devices(api, w)
    assert before["desired_version"] == 1
    assert before["applied_version"] is None
    assert before["in_sync"] is False
    assert before["online"] is True  # the twin poll just now counts as seen

    report = {
        "applied_version": 1,
        "applied_document_hash": document.document_hash(doc),
        "applied_at": "2026-12-14T19:45:13.5+01:00",
        "recording_trial_id": None,
        "firmware": "exo-fw 2.1",
        "battery_pct": 81.5,
        "rejected": None,
        "clock_offset_s": -0.012,
        "dead_letter_chunks": 2,
    }
    stored = await api.client.post(f"{API}/device/state/reported", json=report, headers=w.device)
    assert stored.status_code == 200, stored.text
    assert stored.json()["dead_letter_chunks"] == 2
    assert stored.json()["applied_at"] == "2026-12-14T18:45:13.500000Z"  # UTC
    assert stored.json()["firmware"] == "exo-fw 2.1"
    twin = (await _state(api, w)).json()
    assert twin["reported"]["applied_version"] == 1
    assert twin["reported"]["received_at"].endswith("Z")
    listed = await _devices(api, w)
    assert (listed["applied_version"], listed["in_sync"], listed["online"]) == (1, True, True)
    assert listed["last_rejection"] is None
    assert listed["active_trial"] is None
    assert listed["last_seen_at"] is not None
    await api.client.post(f"{API}/device/state/reported", json=report, headers=w.device)
    applied = _audits(api, "device.applied")
    assert len(applied) == 1  # the repeat changed nothing
    assert applied[0].actor == f"device:{w.serial}"
    assert applied[0].after == {
        "applied_version": 1,
        "applied_document_hash": report["applied_document_hash"],
        "applied_at": "2026-12-14T18:45:13.500000Z",
    }

    # Version 2 is approved: the device is out of sync until it reports it; it rejects it.
    await _approve(api, w, (await _propose(api, w, W_S=23.0))["id"])
    trial = await api.client.post(f"{API}/sessions/{session_id}/trials", headers=w.clinician)
    rejection = {
        "version": 2,
        "reason": "the signature does not verify",
        "at": "2026-12-14T20:00:00Z",
    }
    await api.client.post(
        f"{API}/device/state/reported",
        json=report | {"rejected": rejection, "recording_trial_id": trial.json()["id"]},
        headers=w.device,
    )
    later = report | {"firmware": "exo-fw 2.2"}
    await api.client.post(f"{API}/device/state/reported", json=later, headers=w.device)
    listed = await _devices(api, w)
    assert (listed["desired_version"], listed["applied_version"], listed["in_sync"]) == (
        2,
        1,
        False,
    )
    assert listed["last_rejection"] == rejection | {"at": "2026-12-14T20:00:00Z"}
    assert listed["active_trial"]["id"] == trial.json()["id"]
    rejected = _audits(api, "device.document_rejected")
    assert [e.after for e in rejected] == [rejection]
    assert len(_audits(api, "device.applied")) == 1


async def test_a_device_not_seen_for_90_s_is_offline(api: Api) -> None:
    w = _world(api)
    await api.client.post(f"{API}/device/state/reported", json={"firmware": "f"}, headers=w.device)
    assert (await _devices(api, w))["online"] is True
    assert (await _devices(api, w))["in_sync"] is True  # nothing desired, nothing applied
    with api.db() as s:
        device = s.get(DeviceRow, w.device_id)
        assert device is not None
        device.last_seen_at = utcnow() - timedelta(seconds=91)
    assert (await _devices(api, w))["online"] is False


class Subscriber:
    """A paho client in its own thread that collects the messages of one topic."""

    def __init__(self, topic: str) -> None:
        self.messages: queue.Queue[mqtt.MQTTMessage] = queue.Queue()
        self.subscribed = threading.Event()
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2)
        self.client.on_message = lambda _c, _u, message: self.messages.put(message)
        self.client.on_subscribe = lambda *_args: self.subscribed.set()
        self.client.connect(MQTT_HOST, MQTT_PORT)
        self.client.subscribe(topic, qos=1)
        self.client.loop_start()
        assert self.subscribed.wait(5)

    async def next(self, timeout_s: float = 5) -> mqtt.MQTTMessage:
        return await asyncio.to_thread(self.messages.get, timeout=timeout_s)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


async def _connected(api: Api) -> None:
    for _ in range(100):
        if api.app.state.mqtt.client.is_connected():
            return
        await asyncio.sleep(0.05)
    raise AssertionError("the server did not connect to the broker")


async def test_two_servers_in_one_process_stay_connected_to_the_broker(
    settings: Settings, broker: str, tmp_path: Path
) -> None:
    """Each publisher has its own client id: with one id the broker drops each in turn."""
    other = settings.model_copy(update={"data_dir": tmp_path / "other"})
    async with (
        serving(settings.model_copy(update={"mqtt_url": broker})) as first,
        serving(other.model_copy(update={"mqtt_url": broker})) as second,
    ):
        await _connected(first)
        await _connected(second)
        await asyncio.sleep(1.5)  # a taken-over session is dropped within moments
        assert first.app.state.mqtt.client.is_connected()
        assert second.app.state.mqtt.client.is_connected()


async def test_mqtt_publishes_the_desired_state_retained(settings: Settings, broker: str) -> None:
    serial = f"MQ-{uuid.uuid4().hex[:10]}"  # retained messages outlive the test: a fresh topic
    topic = f"exotune/devices/{serial}/desired"
    # Reports over MQTT are opted into (in production only with an authenticating broker).
    configured = settings.model_copy(update={"mqtt_url": broker, "mqtt_accept_reports": True})
    async with serving(configured) as api:
        await _connected(api)
        w = _world(api, serial=serial)
        await _open_session(api, w)
        proposed = await _propose(api, w, W_SD=7.5)
        first = Subscriber(topic)
        try:
            await _approve(api, w, proposed["id"])
            twin = await _state(api, w)
            expected = twin.json()["desired"] | {"etag": twin.headers["ETag"]}
            for _ in range(5):  # the session's own state (the defaults, v0) may come first
                message = await first.next()
                if (json.loads(message.payload)["threshold_set"] or {}).get("version"):
                    break
            assert message.qos == 1
            assert json.loads(message.payload) == expected
            document.verify(
                json.loads(message.payload)["threshold_set"],
                public_key=await _public_key(api),
                device_serial=serial,
                exo_model="ewalk",
            )
            late = Subscriber(topic)
            try:
                retained = await late.next()
                assert retained.retain
                assert json.loads(retained.payload) == expected
            finally:
                late.close()

            # A report published on the device's topic is stored like a REST report.
            report = {"applied_version": 1, "firmware": "mqtt-fw"}
            report["applied_document_hash"] = document.document_hash(expected["threshold_set"])
            first.client.publish(f"exotune/devices/{serial}/reported", json.dumps(report), qos=1)
            for _ in range(100):
                listed = await _devices(api, w)
                if listed["applied_version"] == 1:
                    break
                await asyncio.sleep(0.05)
            assert (listed["applied_version"], listed["in_sync"]) == (1, True)
            assert len(_audits(api, "device.applied")) == 1
        finally:
            first.client.publish(topic, b"", qos=1, retain=True).wait_for_publish(5)  # clear
            first.close()


async def test_an_unreachable_broker_does_not_stop_the_server(settings: Settings) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # closed again: nothing listens there
    async with serving(settings.model_copy(update={"mqtt_url": f"mqtt://127.0.0.1:{port}"})) as api:
        w = _world(api)
        await _open_session(api, w)
        assert (await _state(api, w)).status_code == 200
        assert not api.app.state.mqtt.client.is_connected()


def test_the_signing_key_is_created_once_private_and_reused(tmp_path: Path) -> None:
    path = tmp_path / "keys" / "signing-key.pem"
    start = threading.Barrier(8)
    found: list[str] = []

    def first_start() -> None:
        start.wait()
        found.append(signing.load_or_create(path).key_id)

    threads = [threading.Thread(target=first_start) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(set(found)) == 1  # concurrent first starts agree on one key
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert os.listdir(path.parent) == ["signing-key.pem"]  # no temporary files left
    assert signing.load_or_create(path).key_id == found[0]

    (tmp_path / "rsa.pem").write_text(
        "-----BEGIN PRIVATE KEY-----\nAAAA\n-----END PRIVATE KEY-----\n"
    )
    with pytest.raises(signing.SigningKeyError, match="PEM"):
        signing.load_or_create(tmp_path / "rsa.pem")


async def test_the_server_key_is_made_at_first_start_and_kept(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data")
    async with serving(settings) as api:
        first = (await api.client.get(f"{API}/device/signing-key")).json()
    key_file = settings.data_dir / "signing-key.pem"
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    async with serving(settings) as api:
        second = (await api.client.get(f"{API}/device/signing-key")).json()
    assert second == first
    assert first["algorithm"] == "Ed25519"
    assert first["pem"].startswith("-----BEGIN PUBLIC KEY-----")
    public = document.public_key_from_base64(first["public_key"])
    assert document.key_id(public) == first["key_id"]


async def test_mqtt_reports_are_ignored_unless_accepted(settings: Settings, broker: str) -> None:
    # On a broker anyone may publish to, a report on a device's topic proves nothing.
    serial = f"MQ-{uuid.uuid4().hex[:10]}"
    async with serving(settings.model_copy(update={"mqtt_url": broker})) as api:
        await _connected(api)
        w = _world(api, serial=serial)
        forger = Subscriber(f"exotune/devices/{serial}/desired")
        try:
            report = {"applied_version": 3, "applied_document_hash": "0" * 64, "firmware": "x"}
            forger.client.publish(
                f"exotune/devices/{serial}/reported", json.dumps(report), qos=1
            ).wait_for_publish(5)
            await asyncio.sleep(1.0)  # the worker would have stored it well within this
            listed = await _devices(api, w)
            assert listed["applied_version"] is None
            assert _audits(api, "device.applied") == []
        finally:
            forger.close()


async def test_a_code_reused_by_another_subject_does_not_keep_the_first_subjects_set(
    api: Api,
) -> None:
    """Review finding H1: B (SIM-x, v2 approved) on the device; B renamed, A renamed to B's old
    code and given the device with its v1. The device compared codes, held "SIM-x v2", and
    refused A's v1 (and A's defaults) as a replay: it ran B's set on A. Documents carry the
    subject's id now; the device orders by it."""
    b = _world(api)
    await _open_session(api, b)
    await _approve(api, b, (await _propose(api, b, W_S=21.0))["id"])
    await _approve(api, b, (await _propose(api, b, W_S=22.5))["id"])
    applier = ThresholdApplier(
        device_serial=b.serial,
        exo_model="ewalk",
        public_key=await _public_key(api),
        sample_rate_hz=100.0,
        grf_reference=700.0,
    )
    held = (await _state(api, b)).json()["desired"]
    assert (held["threshold_set"]["version"], held["threshold_set"]["subject_id"]) == (
        2,
        b.subject_id,
    )
    assert applier.offer(held["threshold_set"]).status is OfferStatus.PENDING
    assert applier.apply_if_idle() is not None
    b_code = held["threshold_set"]["subject_code"]

    with api.db() as s:
        a_subject = make_subject(s, exo_model="ewalk")
    a = World(b.clinician, b.clinician_email, b.device, b.device_id, b.serial, a_subject.id)
    for what, subject_id, code in (
        ("B", b.subject_id, f"OLD-{b.serial}"),
        ("A", a.subject_id, b_code),
    ):
        renamed = await api.client.patch(
            f"{API}/subjects/{subject_id}", json={"code": code}, headers=b.clinician
        )
        assert renamed.status_code == 200, (what, renamed.text)
    ended = await api.client.post(f"{API}/sessions/{held['session_id']}/end", headers=b.clinician)
    assert ended.status_code == 200
    await _open_session(api, a)
    for step in ("defaults", "approved"):
        if step == "approved":
            await _approve(api, a, (await _propose(api, a, W_S=25.0))["id"])
        doc = (await _state(api, a)).json()["desired"]["threshold_set"]
        assert (doc["subject_code"], doc["subject_id"]) == (b_code, a.subject_id)
        offered = applier.offer(doc)
        assert offered.status is OfferStatus.PENDING, (step, offered.reason)
        assert applier.apply_if_idle() is not None
    assert applier.thresholds[Transition.W_S] == 25.0  # A's own v1, not B's v2
    replayed = applier.offer(held["threshold_set"])  # B's document under the same code
    assert replayed.status is OfferStatus.REJECTED
    assert "not after the held one" in (replayed.reason or "")
