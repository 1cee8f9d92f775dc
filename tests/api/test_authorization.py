"""Authorization matrix: every endpoint × {anonymous, observer, clinician, admin, device, other}.

"device" is the device of the session the trials belong to; "other_device" is any other.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
from sqlalchemy.orm import Session

from exotune.server.app import create_app
from exotune.server.db.models import LabelRow, ThresholdSetRow, TuningJobRow, VisitSessionRow
from exotune.server.services.sessions import new_trial
from exotune.server.services.trial_import import import_trial
from exotune.server.settings import Settings

from .factories import PASSWORD, make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import trial_csv

pytestmark = pytest.mark.anyio

CALLERS = ("anonymous", "observer", "clinician", "admin", "device", "other_device")
LOGIN_EMAIL = "matrix@clinic.example"
MATRIX_SUBJECT = "SIM-M"
IDS: dict[str, int] = {}  # filled by the matrix test before the cases run
SESSION_DEVICE_TOKEN: list[str] = []
_n = itertools.count(1)


@dataclass(frozen=True)
class Case:
    """One endpoint and the status each caller must get."""

    method: str
    path: str
    expected: tuple[int, int, int, int, int, int]  # in the order of CALLERS
    json: Callable[[int], dict[str, Any]] | None = None
    form: Callable[[int], dict[str, str]] | None = None
    files: Callable[[int], dict[str, Any]] | None = None
    use: dict[str, str] = field(default_factory=dict)  # path parameter → key of the ids


PUBLIC = (200, 200, 200, 200, 200, 200)
ANY_USER = (401, 200, 200, 200, 401, 401)
USER_CREATES = (401, 201, 201, 201, 401, 401)
CLINICIAN = (401, 403, 201, 201, 401, 401)
ADMIN = (401, 403, 403, 200, 401, 401)
ADMIN_CREATES = (401, 403, 403, 201, 401, 401)
DEVICE_WRITES = (401, 401, 401, 401, 201, 403)
ANY_DEVICE = (401, 401, 401, 401, 200, 200)  # each device sees and reports only its own twin

CASES = [
    Case(
        "POST",
        "/auth/token",
        PUBLIC,
        form=lambda _n: {"username": LOGIN_EMAIL, "password": PASSWORD},
    ),
    Case(
        "POST", "/auth/login", PUBLIC, json=lambda _n: {"email": LOGIN_EMAIL, "password": PASSWORD}
    ),
    Case("POST", "/auth/logout", (401, 204, 204, 204, 401, 401)),
    Case("GET", "/auth/me", ANY_USER),
    Case("PATCH", "/auth/me", ANY_USER, json=lambda n: {"reaction_latency_s": n % 20 / 10}),
    Case("GET", "/users", ADMIN),
    Case(
        "POST",
        "/users",
        ADMIN_CREATES,
        json=lambda n: {"email": f"u{n}@clinic.example", "role": "observer", "password": "x" * 12},
    ),
    Case("GET", "/users/{user_id}", ADMIN),
    Case("PATCH", "/users/{user_id}", ADMIN, json=lambda _n: {"role": "clinician"}),
    Case("POST", "/subjects", CLINICIAN, json=lambda n: {"code": f"M-{n}", "exo_model": "ewalk"}),
    Case("GET", "/subjects", ANY_USER),
    Case("GET", "/subjects/{subject_id}", ANY_USER),
    Case("GET", "/subjects/{subject_id}/trials", ANY_USER),
    Case(
        "PATCH",
        "/subjects/{subject_id}",
        (401, 403, 200, 200, 401, 401),
        json=lambda n: {"notes": f"note {n}"},
    ),
    Case(
        "POST", "/devices", ADMIN_CREATES, json=lambda n: {"serial": f"D-{n}", "exo_model": "other"}
    ),
    Case("GET", "/devices", ANY_USER),
    Case("POST", "/devices/{device_id}/rotate-token", ADMIN),
    Case("GET", "/audit", ADMIN),
    Case("GET", "/audit/verify", ADMIN),
    Case("POST", "/sessions", USER_CREATES, json=lambda _n: {"subject_id": IDS["subject_id"]}),
    Case("GET", "/sessions", ANY_USER),
    Case("GET", "/sessions/{session_id}", ANY_USER),
    # the observer ends the session; the clinician and the admin then find it ended already
    Case(
        "POST",
        "/sessions/{session_id}/end",
        (401, 200, 409, 409, 401, 401),
        use={"session_id": "ending_session_id"},
    ),
    Case("POST", "/sessions/{session_id}/trials", USER_CREATES),
    Case(
        "POST",
        "/sessions/{session_id}/trials/import",
        USER_CREATES,
        files=lambda n: {"file": (f"m{n}.csv", trial_csv(MATRIX_SUBJECT, n=300).encode())},
    ),
    Case("GET", "/trials/{trial_id}", ANY_USER),
    Case("POST", "/trials/{trial_id}/stop", ANY_USER, use={"trial_id": "stopping_trial_id"}),
    Case("GET", "/trials/{trial_id}/samples", ANY_USER),
    Case("GET", "/trials/{trial_id}/evaluation", ANY_USER),
    Case("GET", "/trials/{trial_id}/export.csv", ANY_USER),
    Case("GET", "/trials/{trial_id}/export.parquet", ANY_USER),
    Case("GET", "/cohort.csv", ANY_USER),
    Case(
        "POST",
        "/trials/{trial_id}/labels",
        USER_CREATES,
        json=lambda n: {"t_s": float(n), "mode": "walk", "client_id": f"m-{n}"},
    ),
    Case("GET", "/trials/{trial_id}/labels", ANY_USER),
    Case("PATCH", "/labels/{label_id}", ANY_USER, json=lambda n: {"t_s": float(n)}),
    Case("GET", "/labels/{label_id}/history", ANY_USER),
    Case(
        "DELETE",
        "/labels/{label_id}",
        (401, 204, 204, 204, 401, 401),
        use={"label_id": "deleted_label_id"},
    ),
    Case(
        "PUT",
        "/device/trials/{trial_id}/chunks/{seq}",
        DEVICE_WRITES,
        json=lambda n: {"t0": n, "sample_rate_hz": 100, "thigh_angle_deg": [1.0], "grf": [0.0]},
        use={"trial_id": "recording_trial_id"},
    ),
    Case("GET", "/device/signing-key", PUBLIC),
    Case("GET", "/device/state", ANY_DEVICE),
    Case(
        "POST",
        "/device/state/reported",
        ANY_DEVICE,
        json=lambda n: {"applied_version": None, "firmware": f"fw-{n}"},
    ),
    Case("GET", "/time", PUBLIC),
    Case("GET", "/subjects/{subject_id}/threshold-sets", ANY_USER),
    Case(
        "POST",
        "/subjects/{subject_id}/threshold-sets",
        CLINICIAN,
        json=lambda n: {"thresholds": {"W-S": 20.0 + n / 1000}},
    ),
    # no If-Match: a clinician passes authorization and gets 428 (the rules: test_tuning_flow)
    Case(
        "POST",
        "/threshold-sets/{set_id}/approve",
        (401, 403, 428, 428, 401, 401),
        json=lambda _n: {"password": PASSWORD, "meaning": "approved for use"},
    ),
    # the clinician rejects the proposed set; the admin then finds it rejected already
    Case(
        "POST",
        "/threshold-sets/{set_id}/reject",
        (401, 403, 200, 409, 401, 401),
        json=lambda _n: {"reason": "not for this subject"},
    ),
    Case(
        "POST",
        "/subjects/{subject_id}/tuning-jobs",
        (401, 403, 202, 202, 401, 401),
        json=lambda _n: {"method": "sba", "pair": "W-S"},
    ),
    Case("GET", "/subjects/{subject_id}/tuning-jobs", ANY_USER),
    Case("GET", "/tuning-jobs/{job_id}", ANY_USER),
    Case("POST", "/tuning-jobs/{job_id}/cancel", (401, 403, 200, 409, 401, 401)),
    Case("GET", "/tuning-jobs/{job_id}/events", ANY_USER, use={"job_id": "done_job_id"}),
    Case("GET", "/plots/trials/{trial_id}/timeline", ANY_USER),
    Case("GET", "/subjects/{subject_id}/report.html", ANY_USER),
    Case("GET", "/subjects/{subject_id}/report.pdf", ANY_USER),
    Case("GET", "/plots/subjects/{subject_id}/icf", ANY_USER),
    Case("GET", "/plots/subjects/{subject_id}/threshold-history", ANY_USER),
    # the done job has no result and no observations: users pass authorization and get 409
    Case(
        "GET",
        "/plots/tuning-jobs/{job_id}/accuracy",
        (401, 409, 409, 409, 401, 401),
        use={"job_id": "done_job_id"},
    ),
    Case(
        "GET",
        "/plots/tuning-jobs/{job_id}/surrogate",
        (401, 409, 409, 409, 401, 401),
        use={"job_id": "done_job_id"},
    ),
    Case("GET", "/plots/tuning-jobs/{job_id}/convergence", ANY_USER, use={"job_id": "done_job_id"}),
]


def test_every_documented_route_is_in_the_matrix(settings: Settings) -> None:
    paths = create_app(settings, migrate=False).openapi()["paths"]
    routes = {
        (method.upper(), path.removeprefix(API))
        for path, operations in paths.items()
        if path.startswith(API)
        for method in operations
    }
    assert routes == {(c.method, c.path) for c in CASES}


def credentials(api: Api, caller: str) -> dict[str, str]:
    """Fresh credentials per request: logout and rotation must not spoil the next cell."""
    if caller == "anonymous":
        return {}
    if caller == "device":
        return bearer(SESSION_DEVICE_TOKEN[0])  # never rotated: rotate-token has its own device
    with api.db() as s:
        if caller == "other_device":
            return bearer(make_device(s)[1])
        return bearer(make_token(s, make_user(s, role=caller)))


def _setup(s: Session) -> dict[str, int]:
    """A session of the session device with a labelled imported trial and two recording ones,
    a session without trials to end, and a user to change."""
    user = make_user(s, role="observer")
    subject = make_subject(s, code=MATRIX_SUBJECT)
    device, token = make_device(s)
    SESSION_DEVICE_TOKEN[:] = [token]
    visit = VisitSessionRow(subject_id=subject.id, device_id=device.id, created_by=user.id)
    s.add(visit)
    s.flush()
    trial = import_trial(
        s,
        session_id=visit.id,
        data=trial_csv(MATRIX_SUBJECT).encode(),
        filename="matrix.csv",
        user_id=user.id,
        actor="system",
    )
    recording = new_trial(s, visit=visit, status="recording")
    stopping = new_trial(s, visit=visit, status="recording")
    ending = VisitSessionRow(subject_id=subject.id, created_by=user.id)
    s.add(ending)
    labels = s.query(LabelRow).filter_by(trial_id=trial.id).order_by(LabelRow.t_s).all()
    proposed = ThresholdSetRow(
        subject_id=subject.id, version=1, status="proposed", document={}, source_method="manual"
    )
    queued = TuningJobRow(subject_id=subject.id, method="bo", pair="W-S", status="queued")
    done = TuningJobRow(subject_id=subject.id, method="bo", pair="W-S", status="succeeded")
    s.add_all([proposed, queued, done])
    s.flush()
    return {
        "subject_id": subject.id,
        "device_id": make_device(s)[0].id,
        "session_id": visit.id,
        "ending_session_id": ending.id,
        "trial_id": trial.id,
        "recording_trial_id": recording.id,
        "stopping_trial_id": stopping.id,
        "label_id": labels[-1].id,
        "deleted_label_id": labels[-2].id,
        "set_id": proposed.id,
        "job_id": queued.id,
        "done_job_id": done.id,
        "user_id": make_user(s, role="observer").id,
    }


def path_ids(case: Case, ids: dict[str, int], n: int) -> dict[str, int]:
    """The ids to put in the case's path (a fresh seq per request)."""
    return ids | {name: ids[key] for name, key in case.use.items()} | {"seq": n}


async def test_authorization_matrix(api: Api) -> None:
    with api.db() as s:
        make_user(s, email=LOGIN_EMAIL)
        ids = _setup(s)
    IDS.clear()
    IDS.update(ids)
    mismatches = []
    for case in CASES:
        for caller, expected in zip(CALLERS, case.expected, strict=True):
            n = next(_n)
            response = await api.client.request(
                case.method,
                API + case.path.format(**path_ids(case, ids, n)),
                headers=credentials(api, caller),
                json=case.json(n) if case.json else None,
                data=case.form(n) if case.form else None,
                files=case.files(n) if case.files else None,
            )
            api.client.cookies.clear()  # the login cell's session cookie is not the next caller's
            is_json = response.headers.get("content-type", "").startswith("application/json")
            body = response.json() if response.content and is_json else {}
            if response.status_code >= 400:
                assert set(body) == {"detail"}, body
                assert body["detail"].endswith("."), body
            if response.status_code != expected:
                mismatches.append(
                    f"{case.method} {case.path} as {caller}: {response.status_code} "
                    f"(expected {expected}) {body}"
                )
    assert not mismatches, "\n".join(mismatches)
