"""The rows of the authorization matrix: every route the app serves, who may call it, and
what one request of it sends (test_authorization.py runs them)."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

from sqlalchemy.orm import Session

from api.factories import PASSWORD, make_subject, make_user
from api.helpers import API
from api.trialdata import trial_csv
from exotune.server.db.base import utcnow
from exotune.server.db.models import (
    ExplorationGrantRow,
    LabelRow,
    PersonalizationRunRow,
    ThresholdSetRow,
    TuningJobRow,
    VisitSessionRow,
)
from exotune.server.services.sessions import new_trial
from exotune.server.services.set_verdicts import UNPROVEN
from exotune.server.services.threshold_sets import propose_manual

from ._authz_support import LOGIN_EMAIL, WORLD_SUBJECT, Rule, World, fresh_device

_n = itertools.count(1)  # unique values across cells
Params = dict[str, Any]


@dataclass(frozen=True)
class Cell:
    """What one request of a case needs: path parameters and extra headers."""

    params: Params = field(default_factory=dict)
    headers: dict[str, str] = field(default_factory=dict)


def _world(_s: Session, _w: World) -> Cell:
    return Cell()


def _fresh_session(s: Session, w: World) -> Cell:
    visit = VisitSessionRow(subject_id=w.subject_id, created_by=make_user(s).id)
    s.add(visit)
    s.flush()
    return Cell({"session_id": visit.id})


def _fresh_recording_trial(s: Session, w: World) -> Cell:
    visit = s.get(VisitSessionRow, w.session_id)
    assert visit is not None
    return Cell({"trial_id": new_trial(s, visit=visit, status="recording").id})


def _fresh_label(s: Session, w: World) -> Cell:
    n = next(_n)
    label = LabelRow(trial_id=w.trial_id, client_id=f"rel-{n}", mode="walk", pressed_t_s=n, t_s=n)
    s.add(label)
    s.flush()
    return Cell({"label_id": label.id})


def _fresh_proposed_set(s: Session, _w: World) -> Cell:
    subject = make_subject(s)
    row = propose_manual(
        s, subject_id=subject.id, document={"thresholds": {"W-S": 20.0}}, user=make_user(s)
    )
    return Cell({"set_id": row.id}, {"If-Match": f'"{row.version}"'})


def _fresh_queued_job(s: Session, w: World) -> Cell:
    job = TuningJobRow(subject_id=w.subject_id, method="sba", pair="W-S", status="queued")
    s.add(job)
    s.flush()
    return Cell({"job_id": job.id})


def _fresh_run(s: Session, w: World) -> Cell:
    owner = make_user(s, role="clinician")
    visit = VisitSessionRow(subject_id=w.subject_id, created_by=owner.id)
    s.add(visit)
    s.flush()
    run = PersonalizationRunRow(
        session_id=visit.id,
        subject_id=w.subject_id,
        method="bo",
        pairs=["W-SD/SD-W"],
        budget_per_pair=30,
        step_iterations=10,
        quiet_s=3600.0,
        created_by=owner.id,
    )
    s.add(run)
    s.flush()
    return Cell({"run_id": run.id})


def _explorable(s: Session) -> tuple[VisitSessionRow, ThresholdSetRow]:
    """An open session with a device and no recording trial, and a proposed set of its subject."""
    subject = make_subject(s)
    device = fresh_device(s)
    visit = VisitSessionRow(subject_id=subject.id, device_id=device.id, created_by=make_user(s).id)
    s.add(visit)
    s.flush()
    row = propose_manual(
        s, subject_id=subject.id, document={"thresholds": {"W-S": 20.0}}, user=make_user(s)
    )
    return visit, row


def _fresh_explorable_set(s: Session, _w: World) -> Cell:
    visit, row = _explorable(s)
    return Cell({"set_id": row.id, "session_id": visit.id}, {"If-Match": f'"{row.version}"'})


def _fresh_grant(s: Session, _w: World) -> Cell:
    visit, row = _explorable(s)
    grant = ExplorationGrantRow(
        threshold_set_id=row.id,
        session_id=visit.id,
        status="pending",
        max_duration_s=300,
        granted_by=visit.created_by,
        bind_before=utcnow() + timedelta(seconds=1800),
    )
    s.add(grant)
    s.flush()
    return Cell({"grant_id": grant.id})


def _fresh_device(s: Session, _w: World) -> Cell:
    return Cell({"device_id": fresh_device(s).id})


def _fresh_user(s: Session, _w: World) -> Cell:
    return Cell({"user_id": make_user(s).id})


def _schema_name(_s: Session, _w: World) -> Cell:
    return Cell({"name": "device-state"})


Body = Callable[[World, int], dict[str, Any]]


@dataclass(frozen=True)
class Case:
    """One route: who may call it, what success answers, and what a request sends."""

    method: str
    path: str
    rule: Rule
    ok: int = 200
    json: Body | None = None
    form: Body | None = None
    files: Body | None = None
    cell: Callable[[Session, World], Cell] = _world


def _chunk(_w: World, n: int) -> dict[str, Any]:
    return {"t0": float(n), "sample_rate_hz": 100, "thigh_angle_deg": [1.0], "grf": [0.0]}


CASES = [
    # outside /api/v1: operations and the frontend
    Case("GET", "/", Rule.PUBLIC),
    Case("GET", "/healthz", Rule.PUBLIC),
    Case("GET", "/readyz", Rule.PUBLIC),
    Case("GET", "/metrics", Rule.PUBLIC),  # documented: keep it off the public network
    Case("GET", "/openapi.json", Rule.PUBLIC),
    Case("HEAD", "/openapi.json", Rule.PUBLIC),
    Case("GET", "/docs", Rule.PUBLIC),
    Case("GET", "/docs/oauth2-redirect", Rule.PUBLIC),
    Case("GET", "/redoc", Rule.PUBLIC),
    Case("GET", "/static/vendor/plotly.min.js", Rule.PUBLIC),
    # authentication
    Case(
        "POST",
        API + "/auth/token",
        Rule.PUBLIC,
        form=lambda _w, _n: {"username": LOGIN_EMAIL, "password": PASSWORD},
    ),
    Case(
        "POST",
        API + "/auth/login",
        Rule.PUBLIC,
        json=lambda _w, _n: {"email": LOGIN_EMAIL, "password": PASSWORD},
    ),
    Case("POST", API + "/auth/logout", Rule.ANY_USER, 204),
    Case("GET", API + "/auth/me", Rule.ANY_USER),
    Case(
        "PATCH",
        API + "/auth/me",
        Rule.ANY_USER,
        json=lambda _w, n: {"reaction_latency_s": n % 20 / 10},
    ),
    # the right current password and the same one as new: checked, refused, nothing changed
    # (a change would end the caller's other sessions, which later cells use)
    Case(
        "POST",
        API + "/auth/password",
        Rule.ANY_USER,
        422,
        json=lambda _w, _n: {"current_password": PASSWORD, "new_password": PASSWORD},
    ),
    # users
    Case("GET", API + "/users", Rule.ADMIN),
    Case(
        "POST",
        API + "/users",
        Rule.ADMIN,
        201,
        json=lambda _w, n: {
            "email": f"rel-u{n}@clinic.example",
            "role": "observer",
            "password": "correct horse battery",
        },
    ),
    Case("GET", API + "/users/{user_id}", Rule.ADMIN, cell=_fresh_user),
    Case(
        "PATCH",
        API + "/users/{user_id}",
        Rule.ADMIN,
        json=lambda _w, _n: {"role": "clinician"},
        cell=_fresh_user,
    ),
    Case(
        "POST",
        API + "/users/{user_id}/password",
        Rule.ADMIN,
        json=lambda _w, _n: {"password": "temporary gait lab"},
        cell=_fresh_user,
    ),
    # subjects
    Case(
        "POST",
        API + "/subjects",
        Rule.CLINICIAN,
        201,
        json=lambda _w, n: {"code": f"S-REL-N{n}", "exo_model": "ewalk"},
    ),
    Case("GET", API + "/subjects", Rule.ANY_USER),
    Case("GET", API + "/subjects/{subject_id}", Rule.ANY_USER),
    Case("GET", API + "/subjects/{subject_id}/trials", Rule.ANY_USER),
    Case("GET", API + "/subjects/{subject_id}/report.html", Rule.ANY_USER),
    Case("GET", API + "/subjects/{subject_id}/report.pdf", Rule.ANY_USER),
    Case(
        "PATCH",
        API + "/subjects/{subject_id}",
        Rule.CLINICIAN,
        json=lambda _w, n: {"notes": f"note {n}"},
    ),
    # devices
    Case(
        "POST",
        API + "/devices",
        Rule.ADMIN,
        201,
        json=lambda _w, n: {"serial": f"EW-REL-{n}", "exo_model": "ewalk"},
    ),
    Case("GET", API + "/devices", Rule.ANY_USER),
    Case("POST", API + "/devices/{device_id}/rotate-token", Rule.ADMIN, cell=_fresh_device),
    # audit
    Case("GET", API + "/audit", Rule.ADMIN),
    Case("GET", API + "/audit/verify", Rule.ADMIN),
    Case("GET", API + "/audit/actions", Rule.ADMIN),
    Case("GET", API + "/audit/export.jsonl", Rule.ADMIN),
    Case("GET", API + "/audit/export.csv", Rule.ADMIN),
    # sessions and trials
    Case(
        "POST",
        API + "/sessions",
        Rule.ANY_USER,
        201,
        json=lambda w, _n: {"subject_id": w.subject_id},
    ),
    Case("GET", API + "/sessions", Rule.ANY_USER),
    Case("GET", API + "/sessions/{session_id}", Rule.ANY_USER),
    Case("POST", API + "/sessions/{session_id}/end", Rule.ANY_USER, cell=_fresh_session),
    Case("POST", API + "/sessions/{session_id}/trials", Rule.ANY_USER, 201, cell=_fresh_session),
    Case(
        "POST",
        API + "/sessions/{session_id}/trials/import",
        Rule.ANY_USER,
        201,
        files=lambda _w, n: {"file": (f"rel{n}.csv", trial_csv(WORLD_SUBJECT, n=300).encode())},
        cell=_fresh_session,
    ),
    Case("GET", API + "/trials/{trial_id}", Rule.ANY_USER),
    Case("POST", API + "/trials/{trial_id}/stop", Rule.ANY_USER, cell=_fresh_recording_trial),
    Case("GET", API + "/trials/{trial_id}/samples", Rule.ANY_USER),
    Case("GET", API + "/trials/{trial_id}/evaluation", Rule.ANY_USER),
    # exports (docs/export.md)
    Case("GET", API + "/trials/{trial_id}/export.csv", Rule.ANY_USER),
    Case("GET", API + "/trials/{trial_id}/export.parquet", Rule.ANY_USER),
    Case("GET", API + "/cohort.csv", Rule.ANY_USER),
    # labels
    Case(
        "POST",
        API + "/trials/{trial_id}/labels",
        Rule.ANY_USER,
        201,
        json=lambda _w, n: {"t_s": float(n), "mode": "walk", "client_id": f"rel-new-{n}"},
    ),
    Case("GET", API + "/trials/{trial_id}/labels", Rule.ANY_USER),
    Case(
        "PATCH",
        API + "/labels/{label_id}",
        Rule.ANY_USER,
        json=lambda _w, n: {"t_s": float(n)},
        cell=_fresh_label,
    ),
    Case("GET", API + "/labels/{label_id}/history", Rule.ANY_USER),
    Case("DELETE", API + "/labels/{label_id}", Rule.ANY_USER, 204, cell=_fresh_label),
    # the device side
    Case(
        "PUT",
        API + "/device/trials/{recording_trial_id}/chunks/{seq}",
        Rule.OWN_DEVICE,
        201,
        json=_chunk,
    ),
    Case("GET", API + "/device/signing-key", Rule.PUBLIC),
    # the device channel's contract: published files, no login (docs/device-channel.md §6)
    Case("GET", API + "/device/asyncapi.json", Rule.PUBLIC),
    Case("GET", API + "/device/schemas/{name}.json", Rule.PUBLIC, cell=_schema_name),
    Case("GET", API + "/device/state", Rule.ANY_DEVICE),
    Case(
        "POST",
        API + "/device/state/reported",
        Rule.ANY_DEVICE,
        json=lambda _w, n: {"firmware": f"fw-{n}"},
    ),
    Case("GET", API + "/time", Rule.PUBLIC),
    # threshold sets and tuning
    Case("GET", API + "/subjects/{subject_id}/threshold-sets", Rule.ANY_USER),
    Case(
        "POST",
        API + "/subjects/{subject_id}/threshold-sets",
        Rule.CLINICIAN,
        201,
        json=lambda _w, n: {"thresholds": {"W-S": 20.0 + n % 1000 / 1000}},
    ),
    Case(
        "POST",
        API + "/threshold-sets/{set_id}/approve",
        Rule.CLINICIAN,
        # a fresh subject has no labelled trial: its set is unproven (issue 16)
        json=lambda _w, _n: {
            "password": PASSWORD,
            "meaning": "approved for use",
            "approve_despite": [UNPROVEN],
        },
        cell=_fresh_proposed_set,
    ),
    Case(
        "POST",
        API + "/threshold-sets/{set_id}/reject",
        Rule.CLINICIAN,
        json=lambda _w, _n: {"reason": "not for this subject"},
        cell=_fresh_proposed_set,
    ),
    Case(
        "POST",
        API + "/subjects/{subject_id}/tuning-jobs",
        Rule.CLINICIAN,
        202,
        json=lambda _w, _n: {"method": "sba", "pair": "W-S"},
    ),
    Case("GET", API + "/subjects/{subject_id}/tuning-jobs", Rule.ANY_USER),
    Case("GET", API + "/tuning-jobs", Rule.ANY_USER),
    Case("GET", API + "/tuning-jobs/{done_job_id}", Rule.ANY_USER),
    Case("POST", API + "/tuning-jobs/{job_id}/cancel", Rule.CLINICIAN, cell=_fresh_queued_job),
    Case("GET", API + "/tuning-jobs/{done_job_id}/events", Rule.ANY_USER),
    # personalization runs (docs/personalization.md)
    Case(
        "POST",
        API + "/sessions/{session_id}/personalization-runs",
        Rule.CLINICIAN,
        201,
        json=lambda _w, _n: {"pairs": ["W-SD/SD-W"], "quiet_s": 3600.0},
        cell=_fresh_session,
    ),
    Case("GET", API + "/sessions/{session_id}/personalization-runs", Rule.ANY_USER),
    Case("GET", API + "/personalization-runs/{run_id}", Rule.ANY_USER, cell=_fresh_run),
    Case("POST", API + "/personalization-runs/{run_id}/stop", Rule.CLINICIAN, cell=_fresh_run),
    Case("POST", API + "/trials/{trial_id}/labels-done", Rule.ANY_USER),
    # exploration trials (docs/personalization.md; the matrix's server has them on)
    Case(
        "POST",
        API + "/threshold-sets/{set_id}/explore",
        Rule.CLINICIAN,
        201,
        json=lambda w, _n: {"session_id": w.session_id, "password": PASSWORD},
        cell=_fresh_explorable_set,
    ),
    Case("GET", API + "/sessions/{session_id}/exploration-grants", Rule.ANY_USER),
    Case("GET", API + "/exploration-grants/{grant_id}", Rule.ANY_USER, cell=_fresh_grant),
    Case("POST", API + "/exploration-grants/{grant_id}/revoke", Rule.CLINICIAN, cell=_fresh_grant),
    # plots (the done job has no result: users pass authorization and get 409 there)
    Case("GET", API + "/plots/trials/{trial_id}/timeline", Rule.ANY_USER),
    Case("GET", API + "/plots/subjects/{subject_id}/icf", Rule.ANY_USER),
    Case("GET", API + "/plots/subjects/{subject_id}/threshold-history", Rule.ANY_USER),
    # no transition asked for: users pass authorization and get 422 there
    Case("GET", API + "/plots/subjects/{subject_id}/overlay", Rule.ANY_USER, 422),
    Case("GET", API + "/plots/tuning-jobs/{done_job_id}/accuracy", Rule.ANY_USER, 409),
    Case("GET", API + "/plots/tuning-jobs/{done_job_id}/surrogate", Rule.ANY_USER, 409),
    Case("GET", API + "/plots/tuning-jobs/{done_job_id}/convergence", Rule.ANY_USER),
    # personalization runs: the shadow scoreboard
    Case("GET", API + "/personalization-runs/{run_id}/scoreboard", Rule.ANY_USER, cell=_fresh_run),
]

# Not HTTP: their cells are test_live_socket_matrix's (hello, or close code 4401) and
# test_device_stream_matrix's (a chunk frame's ack status, or close code 4401).
LIVE_SOCKET = API + "/trials/{trial_id}/live"
DEVICE_STREAM = API + "/device/stream"
WEBSOCKETS = {LIVE_SOCKET: Rule.ANY_USER, DEVICE_STREAM: Rule.OWN_DEVICE}

# Placeholders whose value is a world object of another name than the route's parameter.
RENAMED = {"recording_trial_id": "trial_id", "done_job_id": "job_id"}


def route_template(path: str) -> str:
    for ours, theirs in RENAMED.items():
        path = path.replace("{" + ours + "}", "{" + theirs + "}")
    return path
