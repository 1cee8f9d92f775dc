"""The published JSON Schemas and AsyncAPI payloads, against real messages (issue 22 #3).

Real parts only: the app on SQLite and PostgreSQL, its signed documents, twin answers and
reports, the report body the device client builds (``exotune.device.reported_state``), and,
on the real Mosquitto at 127.0.0.1:1883 (skipped without it, required with
EXOTUNE_REQUIRE_MQTT=1), the retained ``…/desired`` message and the acknowledgements of the
server's MQTT chunk path. Each message is checked against the served schema file and against
its message's payload in the served AsyncAPI document (tests/api/contract_support.py). The
schemas also refuse what a device must refuse: each mutation of a real document below is
invalid. And the files are what the code writes now, so they cannot drift from it.
"""

from __future__ import annotations

import asyncio
import copy
import json
import random
import time
import uuid
from collections.abc import Callable
from typing import Any

import httpx
import pytest

from exotune.device import document
from exotune.device.applier import OfferStatus, ThresholdApplier
from exotune.device.clock import ServerClock
from exotune.device.reported_state import StateReporter
from exotune.server import contract
from exotune.server.contract.render import rendered
from exotune.server.settings import Settings

from .contract_support import Contract, served_contract
from .helpers import API, Api, bearer, serving
from .test_device_twin import (
    Subscriber,
    _approve,
    _connected,
    _open_session,
    _propose,
    _public_key,
    _state,
    _world,
)
from .test_exploration import _explore, _on
from .test_exploration import _world as _exploration_world
from .test_mqtt_chunks import FakeDevice, chunk_body, unique_serial

pytestmark = pytest.mark.anyio

Mutation = Callable[[dict[str, Any]], None]


def test_the_published_files_are_what_the_code_writes() -> None:
    stale = [name for name, data in rendered().items() if contract.published_bytes(name) != data]
    assert stale == [], f"{stale} differ from the code: run python -m exotune.server.contract"


def _walk(value: Any) -> list[dict[str, Any]]:
    if isinstance(value, dict):
        return [value, *(found for item in value.values() for found in _walk(item))]
    if isinstance(value, list):
        return [found for item in value for found in _walk(item)]
    return []


def test_the_schemas_mean_the_same_in_draft_07_and_2020_12() -> None:
    """AsyncAPI reads them as draft-07: no keyword whose meaning differs from 2020-12."""
    from jsonschema import Draft7Validator, Draft202012Validator

    for name in contract.SCHEMA_FILES:
        schema = json.loads(contract.published_bytes(contract.SCHEMA_FILES[name]))
        Draft202012Validator.check_schema(schema)
        Draft7Validator.check_schema(schema)
        for part in _walk(schema):
            assert not {"prefixItems", "dependentRequired", "unevaluatedProperties"} & set(part)
            ref = part.get("$ref")
            if isinstance(ref, str):  # draft-07 ignores a $ref's siblings
                assert set(part) == {"$ref"}, (name, part)
                assert ref.removeprefix("#/$defs/") in schema["$defs"], (name, ref)


async def test_the_files_are_served_as_they_are_without_login(api: Api) -> None:
    for name, file_name in contract.SCHEMA_FILES.items():
        answer = await api.client.get(f"{API}/device/schemas/{name}.json")
        assert answer.status_code == 200
        assert answer.headers["content-type"] == "application/schema+json"
        assert answer.content == contract.published_bytes(file_name)
    answer = await api.client.get(f"{API}/device/asyncapi.json")
    assert answer.headers["content-type"] == "application/json"
    assert answer.content == contract.published_bytes(contract.ASYNCAPI_FILE)
    for unknown in ("nope", "threshold-document.schema", "ASYNCAPI", "..", "%2E%2E"):
        refused = await api.client.get(f"{API}/device/schemas/{unknown}.json")
        assert refused.status_code == 404, unknown
        assert "there are: chunk, device-state" in refused.json()["detail"]
    for outside in ("..%2Fasyncapi", "..%2F..%2F..%2Fopenapi", "%2Fetc%2Fpasswd"):
        # a decoded "/" matches no route at all: 404, never a file
        refused = await api.client.get(f"{API}/device/schemas/{outside}.json")
        assert refused.status_code == 404, outside
        assert "endpoint" in refused.json()["detail"]


def _device(serial: str, key: Any) -> tuple[ThresholdApplier, StateReporter]:
    """The device client's applier and reporter (the server runs in this process: its clock)."""
    applier = ThresholdApplier(
        device_serial=serial,
        exo_model="ewalk",
        public_key=key,
        sample_rate_hz=100.0,
        grf_reference=700.0,
        server_now=time.time,
    )
    unused = httpx.Client()  # body() sends nothing; the test posts what it builds
    reporter = StateReporter(
        unused,
        applier=applier,
        clock=ServerClock(unused),
        firmware="fw 2.1",
        every_s=30.0,
        rng=random.Random(1),
        on_problem=lambda _problem: None,
        dead_letters=lambda: 0,
    )
    return applier, reporter


async def test_real_documents_twin_answers_and_reports_are_valid(api: Api) -> None:
    found = await served_contract(api)
    w = _world(api)
    empty = (await _state(api, w)).json()  # no session: nothing desired, nothing reported
    found.check("device-state", empty)
    assert (empty["desired"]["threshold_set"], empty["reported"]) == (None, None)

    session_id = await _open_session(api, w)
    defaults = (await _state(api, w)).json()
    found.check("device-state", defaults)
    version_0 = defaults["desired"]["threshold_set"]
    assert (version_0["version"], version_0["approved_by"]) == (0, None)
    found.check("threshold-document", version_0)

    await _approve(api, w, (await _propose(api, w, W_SD=7.5))["id"])
    approved = (await _state(api, w)).json()
    found.check("device-state", approved)
    doc = approved["desired"]["threshold_set"]
    assert (doc["version"], doc["thresholds"]["W-SD"]) == (1, 7.5)
    found.check("threshold-document", doc)

    applier, reporter = _device(w.serial, await _public_key(api))
    assert applier.offer(version_0).status is OfferStatus.PENDING
    assert applier.apply_if_idle() is not None
    tampered = doc | {"version": 9}  # refused by the device: its rejection is reported
    assert applier.offer(tampered).status is OfferStatus.REJECTED
    body = reporter.body(recording_trial_id=None)
    assert (body["applied_version"], body["rejected"]["version"]) == (0, 9)
    found.check("reported-state", body, channel="reported", message="reported")
    stored = await api.client.post(f"{API}/device/state/reported", json=body, headers=w.device)
    assert stored.status_code == 200, stored.text
    after = (await _state(api, w)).json()
    found.check("device-state", after)
    assert after["reported"] == body | {"received_at": after["reported"]["received_at"]}
    assert after["desired"]["session_id"] == session_id


def _mutations() -> dict[str, Mutation]:
    def put(path: str, value: Any) -> Mutation:
        *parents, last = path.split("/")

        def change(doc: dict[str, Any]) -> None:
            target = doc
            for name in parents:
                target = target[name]
            target[last] = value

        return change

    def drop(name: str) -> Mutation:
        return lambda doc: doc.pop(name) and None

    return {
        "a seventh threshold": put("thresholds/W-X", 1.0),
        "five thresholds": lambda doc: doc["thresholds"].pop("SD-W") and None,
        "a threshold outside Ω": put("thresholds/W-SD", 25.5),
        "a threshold as a string": put("thresholds/W-S", "23.3"),
        "no signature": drop("signature"),
        "a signature of 63 bytes": put("signature", "A" * 84 + "=="),
        "a signature that is not base64": put("signature", "!" * 86 + "=="),
        "a key_id that is not hex": put("key_id", "3f2a9c0d11e4b7zz"),
        "a key_id of 15 digits": put("key_id", "3f2a9c0d11e4b7a"),
        "another format": put("format", "exotune.threshold-document/2"),
        "version -1": put("version", -1),
        "version 1.5": put("version", 1.5),
        "no subject_id": drop("subject_id"),
        "an issued_at that is no time": put("issued_at", "yesterday"),
        "an approved_at without a zone": put("approved_at", "2026-12-14 19:45"),
        "an unknown key": put("comment", "hello"),
        "a scope": put("scope", {"single_trial": {}}),
        "an unknown detector setting": put("detector/gain", 2.0),
        "a detector setting outside its envelope": put("detector/icf2_max_mhf_age_s", 3.0),
        "an mhf_lead_s of 0.2 s (DetectorConfig needs < 0.2)": put("detector/mhf_lead_s", 0.2),
        "no detector setting": put("detector", {}),
        "a THR band of three angles": put("thr_band_deg", [62.0, 70.0, 75.0]),
        "an approved set without its id": put("threshold_set_id", None),
        "an unknown exoskeleton": put("exo_model", "ewalk2"),
    }


def _version_0_mutations() -> dict[str, Mutation]:
    def thresholds(doc: dict[str, Any]) -> None:
        doc["thresholds"]["W-SD"] = 7.5

    return {
        "version 0 with other thresholds": thresholds,
        "version 0 naming a set": lambda doc: doc.update(threshold_set_id=3),
        "version 0 with an approver": lambda doc: doc.update(approved_by="a@clinic.example"),
    }


def _refused(found: Contract, name: str, valid: Any, mutations: dict[str, Mutation]) -> None:
    assert found.errors(name, valid) == []
    accepted = []
    for label, mutate in mutations.items():
        changed = copy.deepcopy(valid)
        mutate(changed)
        if not found.errors(name, changed):
            accepted.append(label)
    assert accepted == [], f"{name} accepts {accepted}"


async def test_the_schemas_refuse_what_a_device_refuses(api: Api) -> None:
    found = await served_contract(api)
    w = _world(api)
    await _open_session(api, w)
    version_0 = (await _state(api, w)).json()["desired"]["threshold_set"]
    await _approve(api, w, (await _propose(api, w, W_SD=7.5))["id"])
    approved = (await _state(api, w)).json()
    _refused(found, "threshold-document", approved["desired"]["threshold_set"], _mutations())
    _refused(found, "threshold-document", version_0, _version_0_mutations())
    report = {
        "applied_version": 1,
        "applied_document_hash": document.document_hash(approved["desired"]["threshold_set"]),
        "firmware": "fw",
    }
    _refused(
        found,
        "reported-state",
        report,
        {
            "a hash that is not hex": lambda r: r.update(applied_document_hash="Z" * 64),
            "an upper-case hash": lambda r: r.update(applied_document_hash="A" * 64),
            "a version without its hash": lambda r: r.pop("applied_document_hash") and None,
            "a hash without its version": lambda r: r.update(applied_version=None),
            "no firmware": lambda r: r.pop("firmware") and None,
            "a battery of 101 %": lambda r: r.update(battery_pct=101),
            "an unknown field": lambda r: r.update(colour="red"),
            "an applied_at without a zone": lambda r: r.update(applied_at="2026-12-14T19:45:12"),
        },
    )
    _refused(
        found,
        "device-state",
        approved,
        {
            "no server_time": lambda s: s.pop("server_time") and None,
            "an exploration of null": lambda s: s["desired"].update(exploration=None),
            "a desired document with a seventh threshold": lambda s: s["desired"]["threshold_set"][
                "thresholds"
            ].update({"W-X": 1.0}),
        },
    )


async def test_a_single_trial_document_is_valid_and_is_no_threshold_set(
    settings: Settings,
) -> None:
    async with serving(_on(settings)) as api:
        found = await served_contract(api)
        world = await _exploration_world(api)
        device = bearer(world.device_token)
        applier, reporter = _device(world.serial, await _public_key(api))
        approved = (await api.client.get(f"{API}/device/state", headers=device)).json()
        assert applier.offer(approved["desired"]["threshold_set"]).status is OfferStatus.PENDING
        assert applier.apply_if_idle() is not None
        granted = await _explore(api, world, max_duration_s=120)
        assert granted.status_code == 201, granted.text
        started = await api.client.post(
            f"{API}/sessions/{world.session_id}/trials", headers=world.signer
        )
        assert started.status_code == 201, started.text
        trial_id = started.json()["id"]
        state = (await api.client.get(f"{API}/device/state", headers=device)).json()
        found.check("device-state", state)
        single = state["desired"]["exploration"]
        assert single["scope"]["single_trial"]["trial_id"] == trial_id
        found.check("single-trial-document", single)

        # The device takes it: its report says so, and the twin shows that report.
        offer = applier.offer_exploration(single, recording_trial_id=trial_id, seen_start=True)
        assert offer.status is OfferStatus.PENDING, offer.reason
        applier.apply_if_idle()
        body = reporter.body(recording_trial_id=trial_id)
        assert body["exploration"]["document_hash"] == document.document_hash(single)
        found.check("reported-state", body, channel="reported", message="reported")
        stored = await api.client.post(f"{API}/device/state/reported", json=body, headers=device)
        assert stored.status_code == 200, stored.text
        after = (await api.client.get(f"{API}/device/state", headers=device)).json()
        found.check("device-state", after)
        assert after["reported"]["exploration"] == body["exploration"]

        assert found.errors("threshold-document", single)  # never the device's threshold set
        assert found.errors("single-trial-document", state["desired"]["threshold_set"])
        _refused(
            found,
            "single-trial-document",
            single,
            {
                "a duration of 901 s": lambda d: d["scope"]["single_trial"].update(
                    max_duration_s=901
                ),
                "a not_after that is no time": lambda d: d["scope"]["single_trial"].update(
                    not_after="soon"
                ),
                "version 0": lambda d: d.update(version=0),
                "no scope": lambda d: d.pop("scope") and None,
            },
        )


async def test_the_retained_desired_message_is_valid(settings: Settings, broker: str) -> None:
    serial = f"CS-{uuid.uuid4().hex[:10]}"  # retained messages outlive the test: a fresh topic
    topic = f"exotune/devices/{serial}/desired"
    async with serving(settings.model_copy(update={"mqtt_url": broker})) as api:
        await _connected(api)
        found = await served_contract(api)
        w = _world(api, serial=serial)
        await _open_session(api, w)
        await _approve(api, w, (await _propose(api, w, W_SD=7.5))["id"])
        twin = await _state(api, w)
        expected = twin.json()["desired"] | {"etag": twin.headers["ETag"]}
        late = None
        try:
            for _ in range(50):  # until the approved set's message is the retained one
                late = Subscriber(topic)
                retained = await late.next()
                # the first message of a new subscription: the retained one (a live one, if
                # nothing was retained yet, has retain false and is not what is tested here)
                if retained.retain and json.loads(retained.payload) == expected:
                    break
                late.close()
                late = None
                await asyncio.sleep(0.1)
            assert late is not None, "the approved set was never the retained message"
            assert (retained.retain, retained.qos) == (True, 1)  # the operation's bindings
            found.check(
                "mqtt-desired", json.loads(retained.payload), channel="desired", message="desired"
            )
            bindings = found.asyncapi["operations"]["publishDesired"]["bindings"]["mqtt"]
            assert (bindings["qos"], bindings["retain"]) == (retained.qos, retained.retain)
        finally:
            if late is not None:
                late.client.publish(topic, b"", qos=1, retain=True).wait_for_publish(5)
                late.close()


async def test_real_acks_are_valid(mqtt_api: Api) -> None:
    found = await served_contract(mqtt_api)
    with mqtt_api.db() as s:
        from .factories import make_device, make_recording_trial, make_user

        device_row, _token = make_device(s, serial=unique_serial())
        serial = device_row.serial
        trial_id = make_recording_trial(s, device=device_row, user=make_user(s)).id
    device = FakeDevice(serial)
    try:
        acks = [
            await device.send(trial_id, 0, chunk_body()),
            await device.send(trial_id, 0, chunk_body()),
            await device.send(trial_id, 0, chunk_body(angle=11.0)),
            await device.send(trial_id, 1, b"EXO1 is not a whole header"),
        ]
    finally:
        device.close()
    assert [ack["status"] for ack in acks] == [201, 200, 409, 422]
    for ack in acks:
        found.check("mqtt-ack", ack, channel="acks", message="ack")
    assert found.errors("mqtt-ack", acks[0] | {"status": 418})
    assert found.errors("mqtt-ack", {k: v for k, v in acks[0].items() if k != "content_hash"})
    assert found.errors("mqtt-ack", acks[2] | {"content_hash": acks[0]["content_hash"]})
