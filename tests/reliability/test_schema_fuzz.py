"""Schema fuzzing: schemathesis against the app's own OpenAPI schema, as each role and a device.

Every operation of ``/openapi.json`` gets generated requests, valid (positive) and invalid
(negative) by its documented schema, sent as admin, clinician, observer and device with a fresh
bearer token per request (so ``/auth/logout`` cannot spoil the next one). Checks: no 5xx; every
documented response matches its schema, content type and headers; documented-invalid input is
refused (4xx); an operation that needs credentials refuses the same request without them or
with invalid ones. Path ids are seeded ones for most cases (a subject with labelled trials, a
recording trial with chunks, labels, approved and proposed threshold sets, a finished BO job,
the device of the session), generated for the rest. Hypothesis runs derandomized (a fixed seed),
without shrinking, with ``EXAMPLES`` cases per operation, role and mode (``EXAMPLES_POSTGRES``
on PostgreSQL). The app runs in-process (schemathesis's ASGI transport, the lifespan
included), so a 500 comes with its traceback.

The figures of a run (cases, requests by status) are logged:
``-o log_cli=true --log-cli-level=INFO``.
"""

from __future__ import annotations

import itertools
import logging
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import hypothesis
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase
from hypothesis import strategies as st
from schemathesis import Case, GenerationMode
from schemathesis.core.failures import FailureGroup
from schemathesis.python import asgi
from schemathesis.specs.openapi import checks as openapi_checks

from api.factories import (
    PASSWORD,
    make_device,
    make_recording_trial,
    make_subject,
    make_token,
    make_user,
)
from api.helpers import API, Api, acknowledging, bearer
from api.trialdata import for_subject
from exotune.core.sim import simulate_cohort
from exotune.core.trialio import format_trial
from exotune.server.app import create_app
from exotune.server.db.engine import transaction
from exotune.server.db.models import TuningJobRow, UserRow, VisitSessionRow
from exotune.server.deps import SESSION_COOKIE
from exotune.server.jobs.runner import run_job
from exotune.server.services.sessions import new_trial
from exotune.server.services.trial_import import import_trial
from exotune.server.settings import Settings

from .conftest import FULL, budget

log = logging.getLogger(__name__)

ROLES = ("admin", "clinician", "observer", "device")
BACKENDS = ["sqlite", "postgresql"] if FULL else ["sqlite"]
SUBJECT = "S-REL-01"
# Per operation, role and mode (positive, negative). Full: 15 since 2026-12-24 (30 took ~22 min
# of CI for 73 operations on the 2-core machine, against ~7 min for 56 operations before).
EXAMPLES = budget(2, 15)
# On PostgreSQL fewer: those runs are for what the database itself refuses or mangles
# (types, lengths, constraints, integer ranges), which the same operations meet in their first
# cases; the four roles' checks are the SQLite runs' too. 15 there made the fuzz ~12 min of a
# CI run's test time, the most of any file (docs/benchmarks.md, "Test suite wall time").
EXAMPLES_POSTGRES = budget(2, 8)
SEEDED_COMBINATIONS = 6  # at most this many seeded path-id combinations per operation
CHECKS = [
    schemathesis.checks.not_a_server_error,
    openapi_checks.response_schema_conformance,
    openapi_checks.content_type_conformance,
    openapi_checks.response_headers_conformance,
    openapi_checks.negative_data_rejection,
    openapi_checks.ignored_auth,
]
# Not a timing assertion: a bound on a stuck request (the GSA grid of a surrogate plot takes
# seconds on a busy 2-core machine; schemathesis's default is 10 s).
REQUEST_TIMEOUT_S = 600


class CountingApp:
    """The app, counting the HTTP responses it sends by status (the checks' probes too)."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.statuses: Counter[int] = Counter()

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def counting_send(message: Any) -> None:
            if message["type"] == "http.response.start":
                self.statuses[message["status"]] += 1
            await send(message)

        await self.app(scope, receive, counting_send)


@dataclass
class World:
    """The seeded rows: path-parameter values to aim at, the role users, the device token."""

    ids: dict[str, list[int]]
    users: dict[str, int]
    device_token: str
    recording_trial_id: int
    job_id: int
    cases: Counter[str] = field(default_factory=Counter)


def _trial_files() -> list[str]:
    """Three labelled trials of an outlier subject (a W-SD job has something to tune)."""
    cohort = simulate_cohort(1, seed=1, exo_model="ewalk", profile="outlier", n_trials=3)
    return [format_trial(for_subject(t.trial, SUBJECT)) for t in cohort[0][1]]


def _token(app: Any, user_id: int) -> str:
    with transaction(app.state.sessions) as s:
        return make_token(s, s.get_one(UserRow, user_id))


def seed(app: Any, client: Any) -> World:
    """A subject with three labelled trials and a recording one (with chunks) in a session on
    the device, an empty session, a finished BO job, an approved and a proposed threshold set,
    and a user of each role."""
    settings: Settings = app.state.settings
    with transaction(app.state.sessions) as s:
        users = {role: make_user(s, role=role).id for role in ROLES[:3]}
        victim = make_user(s, role="observer").id
        subject = make_subject(s, code=SUBJECT)
        device, device_token = make_device(s, serial="D-REL-01")
        visit = VisitSessionRow(
            subject_id=subject.id, device_id=device.id, created_by=users["admin"]
        )
        s.add(visit)
        s.flush()
        trials = [
            import_trial(
                s,
                session_id=visit.id,
                data=text.encode(),
                filename=f"rel-{k}.csv",
                user_id=users["clinician"],
                actor="system",
            ).id
            for k, text in enumerate(_trial_files())
        ]
        recording = new_trial(s, visit=visit, status="recording").id
        empty = VisitSessionRow(subject_id=subject.id, created_by=users["admin"])
        job = TuningJobRow(
            subject_id=subject.id,
            method="bo",
            pair="W-SD/SD-W",
            params={"iterations": 6, "seed": 1},
            status="queued",
            progress={},
        )
        s.add_all([empty, job])
        s.flush()
        ids = {
            "subject_id": [subject.id],
            "device_id": [device.id],
            "session_id": [visit.id, empty.id],
            "trial_id": [*trials, recording],
            "user_id": [victim, *users.values()],
            "job_id": [job.id],
            "seq": [0, 1, 2, 3],
        }
        job_id = job.id
    run_job(settings, job_id)  # the one job function, in this thread: the job's plots have data
    device_auth = bearer(device_token)
    for seq in range(3):
        chunk = {"t0": seq * 0.5, "sample_rate_hz": 100.0, "thigh_angle_deg": [10.0] * 50}
        put = client.put(
            f"{API}/device/trials/{recording}/chunks/{seq}",
            json=chunk | {"grf": [0.0] * 50},
            headers=device_auth,
        )
        assert put.status_code == 201, put.text
    clinician = bearer(_token(app, users["clinician"]))
    listed = client.get(f"{API}/subjects/{subject.id}/threshold-sets", headers=clinician)
    (proposed,) = listed.json()  # the job's
    approved = client.post(
        f"{API}/threshold-sets/{proposed['id']}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"} | acknowledging(proposed),
        headers=clinician | {"If-Match": listed.headers["ETag"]},
    )
    assert approved.status_code == 200, approved.text
    manual = client.post(
        f"{API}/subjects/{subject.id}/threshold-sets",
        json={"thresholds": {"W-S": 21.0}},
        headers=clinician,
    )
    assert manual.status_code == 201, manual.text
    labels = client.get(f"{API}/trials/{trials[0]}/labels", headers=clinician).json()
    ids["set_id"] = [proposed["id"], manual.json()["id"]]
    ids["label_id"] = [label["id"] for label in labels[:3]]
    return World(ids, users, device_token, recording_trial_id=recording, job_id=job_id)


def credentials(app: Any, world: World, role: str) -> dict[str, str]:
    """Fresh bearer credentials of ``role``: a logout in one case does not reach the next."""
    if role == "device":
        return bearer(world.device_token)
    return bearer(_token(app, world.users[role]))


def strategy(operation: Any, mode: GenerationMode, world: World) -> st.SearchStrategy[Case]:
    """Cases of ``operation``: with seeded path ids, or with everything generated."""
    names = [p.name for p in operation.path_parameters]
    seeded: list[dict[str, int]] = []
    if names and all(n in world.ids for n in names):
        combinations = itertools.product(*(world.ids[n] for n in names))
        seeded = [
            dict(zip(names, values, strict=True))
            for values in itertools.islice(combinations, SEEDED_COMBINATIONS)
        ]
    # The twin's long poll is bounded: wait=0 (a held request would only measure the clock).
    query = {"wait": 0} if operation.path.endswith("/device/state") else None
    options = [operation.as_strategy(mode, path_parameters=p, query=query) for p in seeded]
    options.append(operation.as_strategy(mode, query=query))
    return st.one_of(*options)


def has_inputs(operation: Any) -> bool:
    """Whether the operation takes anything that can be made invalid (credentials aside)."""
    credential = {("cookie", SESSION_COOKIE), ("header", "authorization")}
    return bool(operation.body) or any(
        (p.location.value, p.name.lower()) not in credential for p in operation.iter_parameters()
    )


@contextmanager
def running(settings: Settings) -> Iterator[tuple[Any, CountingApp, Any]]:
    """The app, counted, and its schema; the lifespan runs on schemathesis's event loop."""
    app = create_app(settings, migrate=True)
    counting = CountingApp(app)
    try:
        schema = schemathesis.openapi.from_asgi("/openapi.json", counting)  # starts the app
        schema.config.update(request_timeout=REQUEST_TIMEOUT_S)
        yield app, counting, schema
    finally:
        asgi.shutdown_lifespans()  # this app's is the only one started


def refuses_without_credentials(case: Case) -> None:
    """The same request without a token, and with an invalid one, gets 401.

    schemathesis's ``ignored_auth`` probes only the device operations: it does not read the
    users' OAuth2 scheme as an ``Authorization`` header, so users' operations are probed here.
    """
    for headers in ({}, bearer("not-a-token")):
        probe = case.call(headers=headers, timeout=REQUEST_TIMEOUT_S)
        assert probe.status_code == 401, (
            f"{case.operation.label} answered {probe.status_code} "
            f"{'without a token' if not headers else 'to an invalid token'}: {probe.text[:200]}"
        )


def fuzz(
    operation: Any,
    mode: GenerationMode,
    world: World,
    auth: Callable[[], dict[str, str]],
    *,
    examples: int,
) -> str | None:
    """Run ``examples`` cases of one operation in one mode; the first failure found, if any."""

    @hypothesis.settings(
        max_examples=examples,
        derandomize=True,
        database=None,
        deadline=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
        report_multiple_bugs=False,
    )
    @hypothesis.given(case=strategy(operation, mode, world))
    def run(case: Case) -> None:
        world.cases[mode.value] += 1
        response = case.call_and_validate(headers=auth(), checks=CHECKS, timeout=REQUEST_TIMEOUT_S)
        if 200 <= response.status_code < 300 and operation.definition.raw.get("security"):
            refuses_without_credentials(case)

    try:
        run()
    except FailureGroup as exc:  # the checks' failures, each with a curl line to reproduce it
        return f"{operation.label} [{mode.value}]: {exc}"
    except Exception:  # the app raised (in-process, a 500 brings its traceback)
        return f"{operation.label} [{mode.value}]: {traceback.format_exc()}"
    return None


@pytest.mark.parametrize("settings", BACKENDS, indirect=True)
@pytest.mark.parametrize("role", ROLES)
def test_every_operation_as_each_role(settings: Settings, role: str) -> None:
    with running(settings) as (app, counting, schema):
        with asgi.get_client(counting) as client:
            world = seed(app, client)
        seeding = sum(counting.statuses.values())
        operations = [result.ok() for result in schema.get_all_operations()]
        failures = []
        examples = EXAMPLES if settings.database_url is None else EXAMPLES_POSTGRES
        for operation in operations:
            modes = [GenerationMode.POSITIVE]
            if has_inputs(operation):
                modes.append(GenerationMode.NEGATIVE)
            for mode in modes:
                failure = fuzz(
                    operation,
                    mode,
                    world,
                    lambda: credentials(app, world, role),
                    examples=examples,
                )
                if failure is not None:
                    failures.append(failure)
        statuses = counting.statuses
        log.info(
            "schema fuzz %s as %s: %d operations, cases %s, %d requests (%s), %d failures",
            "sqlite" if settings.database_url is None else "postgresql",
            role,
            len(operations),
            dict(world.cases),
            sum(statuses.values()) - seeding,
            dict(sorted(statuses.items())),
            len(failures),
        )
    if failures:
        pytest.fail("\n\n".join(failures), pytrace=False)


def test_a_labelled_trial_without_heel_strikes_leaves_the_surrogate_plot_up(
    settings: Settings,
) -> None:
    # Found by the fuzzer: a label on a trial whose GRF never rises made the GSA grid of
    # the surrogate plot raise (500); the plot now says why it has no grid.
    with running(settings) as (app, counting, _schema), asgi.get_client(counting) as client:
        world = seed(app, client)
        observer = bearer(_token(app, world.users["observer"]))
        label = client.post(
            f"{API}/trials/{world.recording_trial_id}/labels",
            json={"t_s": 0.5, "mode": "walk", "client_id": "rel-flat"},
            headers=observer,
        )
        assert label.status_code == 201, label.text
        plot = client.get(f"{API}/plots/tuning-jobs/{world.job_id}/surrogate", headers=observer)
        assert plot.status_code == 200, plot.text
        notes = [a["text"] for a in plot.json()["layout"]["annotations"]]
        assert any("GRF never rises above zero" in note for note in notes), notes


@pytest.mark.anyio
async def test_an_id_beyond_64_bits_is_not_found(api: Api) -> None:
    # Found by the fuzzer: SQLite raised OverflowError on such an id (500).
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
    huge = 2**64
    for path in (f"/subjects/{huge}", f"/tuning-jobs/{huge}", f"/plots/subjects/{huge}/icf"):
        response = await api.client.get(API + path, headers=observer)
        assert response.status_code == 404, (path, response.text)
    response = await api.client.post(f"{API}/sessions", json={"subject_id": huge}, headers=observer)
    assert response.status_code == 404, response.text


@pytest.mark.anyio
async def test_bodies_refuse_values_of_another_json_type(api: Api) -> None:
    # Found by the fuzzer: true was taken for 1.0 as a label time (pydantic's lax mode).
    with api.db() as s:
        user = make_user(s, role="clinician")
        observer = bearer(make_token(s, user))
        subject = make_subject(s)
        trial = make_recording_trial(s, device=make_device(s)[0], user=user)
        subject_id, trial_id = subject.id, trial.id
    for body in ({"t_s": True}, {"t_s": "1.5"}, {"latency_correction_s": False}):
        label = {"t_s": 1.0, "mode": "walk", "client_id": f"c-{len(body)}"} | body
        response = await api.client.post(
            f"{API}/trials/{trial_id}/labels", json=label, headers=observer
        )
        assert response.status_code == 422, (body, response.text)
    response = await api.client.post(f"{API}/sessions", json={"subject_id": True}, headers=observer)
    assert response.status_code == 422, response.text
    response = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=observer
    )
    assert response.status_code == 201, response.text  # an integer is still an integer


def test_the_schema_documents_the_error_body_the_app_sends(settings: Settings) -> None:
    # Found by the fuzzer: 422 was documented as FastAPI's list of validation errors.
    schema = create_app(settings, migrate=False).openapi()
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    errors = [
        response["content"]["application/json"]["schema"]
        for operations in schema["paths"].values()
        for operation in operations.values()
        for status, response in operation["responses"].items()
        if status[0] in "45"
    ]
    assert errors, "no documented error responses"
    assert all(e == {"$ref": "#/components/schemas/Error"} for e in errors)


@pytest.mark.anyio
async def test_a_query_number_beyond_64_bits_is_refused(api: Api) -> None:
    # Found by the fuzzer: SQLite raised OverflowError on such an offset or set id (500).
    with api.db() as s:
        user = make_user(s, role="admin")
        admin = bearer(make_token(s, user))
        trial_id = make_recording_trial(s, device=make_device(s)[0], user=user).id
    huge = 2**64
    for path in (
        f"/sessions?offset={huge}",
        f"/audit?offset={huge}",
        f"/trials/{trial_id}/evaluation?threshold_set_id={huge}",
    ):
        response = await api.client.get(API + path, headers=admin)
        assert 400 <= response.status_code < 500, (path, response.status_code, response.text)


@pytest.mark.anyio
async def test_a_nul_character_in_text_is_refused(api: Api) -> None:
    # Found by the fuzzer on PostgreSQL: psycopg refuses NUL in text, which was a 500.
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
    body = {"code": "S-REL-NUL", "exo_model": "ewalk", "notes": "a\u0000b"}
    response = await api.client.post(f"{API}/subjects", json=body, headers=clinician)
    assert response.status_code in (201, 422), response.text  # SQLite stores it; PostgreSQL: 422
    assert response.status_code == 422 or api.app.state.settings.database_url is None
