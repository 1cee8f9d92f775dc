"""The server's entities (ARCHITECTURE 4). Relationships are ``lazy="raise"``: load explicitly.

Pseudonymous by construction: a subject has a ``code``, never a name. Times are UTC.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    false,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from .base import Base, UtcDateTime, utcnow

ROLES = ("observer", "clinician", "admin")
THRESHOLD_STATUSES = ("proposed", "approved", "superseded", "rejected")
JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
RUN_STATUSES = ("active", "ended")
RUN_END_REASONS = ("approved", "stopped", "budget", "session_ended")
SHADOW_ROLES = ("approved", "candidate")
GRANT_STATUSES = ("pending", "in_force", "done", "revoked", "expired")
DEFAULT_REACTION_LATENCY_S = 0.25


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class UserRow(Base):
    """A person who logs in: observer < clinician < admin."""

    __tablename__ = "users"
    __table_args__ = (CheckConstraint(_in("role", ROLES), name="role"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    email: Mapped[str] = mapped_column(String(320), unique=True)
    password_hash: Mapped[str] = mapped_column(String(255))
    role: Mapped[str] = mapped_column(String(16))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    # The observer's reaction latency (s), subtracted from label presses on the live page.
    reaction_latency_s: Mapped[float] = mapped_column(
        Float, default=DEFAULT_REACTION_LATENCY_S, server_default=text("0.25")
    )
    # When the password was last set (migration 0009 filled older accounts' from created_at;
    # nullable because SQLite cannot add a NOT NULL column without a constant default).
    password_changed_at: Mapped[datetime | None] = mapped_column(UtcDateTime, default=utcnow)
    # Set by an administrator's reset: the user must change the password before anything else.
    must_change_password: Mapped[bool] = mapped_column(
        Boolean, default=False, server_default=false()
    )
    # One more at every change or reset of the password; a token is valid only for the
    # version it was issued against (migration 0011, services/auth.py).
    password_version: Mapped[int] = mapped_column(Integer, default=0, server_default=text("0"))


class AuthTokenRow(Base):
    """A bearer token or a browser session; only the token's hash is stored."""

    __tablename__ = "auth_tokens"
    __table_args__ = (CheckConstraint(_in("kind", ("bearer", "cookie")), name="kind"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    kind: Mapped[str] = mapped_column(String(8))
    csrf_token_hash: Mapped[str | None] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(UtcDateTime)
    revoked_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    # The address the login came from (migration 0008; None before): a successful login
    # ends the failure run of its own (email, address) pair only (services/login_throttle.py).
    client: Mapped[str | None] = mapped_column(String(64))
    # The user's password_version when it was issued (migration 0011).
    password_version: Mapped[int] = mapped_column(Integer, default=0, server_default=text("0"))

    user: Mapped[UserRow] = relationship(lazy="raise")


class LoginFailureRow(Base):
    """One failed login, for rate limiting across server processes."""

    __tablename__ = "login_failures"
    # The newest failures of an email, of an (email, client) pair, of a client (migration 0008).
    __table_args__ = (
        Index("ix_login_failures_email_at", "email", "at"),
        Index("ix_login_failures_pair", "email", "client", "at"),
        Index("ix_login_failures_client_at", "client", "at"),
        Index("ix_login_failures_auth_token", "auth_token_id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    email: Mapped[str] = mapped_column(String(320))
    client: Mapped[str] = mapped_column(String(64))
    at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow, index=True)
    # The session a wrong password came through (a signature, a password change; None for
    # a login): a session's own failures end it (migration 0011).
    auth_token_id: Mapped[int | None] = mapped_column(Integer)
    # A slot taken before its password is verified (services/login_throttle.reserve): true
    # until the password is found wrong; a right one deletes the row (migration 0011).
    pending: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())


LOGIN_SCOPES = ("pair", "client", "account")
_OPEN = text("reported_at IS NULL")


class LoginRefusalRow(Base):
    """Logins refused during one block of one scope: a counter, outside the audit chain.

    The block's first refusal is an ``auth.login_blocked`` audit entry; the further ones
    only count here, until the count goes into one ``auth.logins_refused`` entry
    (``reported_at``). ``email`` is ``""`` for the client scope, ``client`` for the account
    scope. One open row per scope and key (migration 0008).
    """

    __tablename__ = "login_refusals"
    __table_args__ = (
        CheckConstraint(_in("scope", LOGIN_SCOPES), name="scope"),
        Index(
            "uq_login_refusals_open",
            "scope",
            "email",
            "client",
            unique=True,
            sqlite_where=_OPEN,
            postgresql_where=_OPEN,
        ),
        Index("ix_login_refusals_open_until", "until", sqlite_where=_OPEN, postgresql_where=_OPEN),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    scope: Mapped[str] = mapped_column(String(8))
    email: Mapped[str] = mapped_column(String(320))
    client: Mapped[str] = mapped_column(String(64))
    started_at: Mapped[datetime] = mapped_column(UtcDateTime)
    until: Mapped[datetime] = mapped_column(UtcDateTime)
    blocked_entry_id: Mapped[int | None] = mapped_column(Integer)
    refused: Mapped[int] = mapped_column(Integer, default=0)
    first_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    last_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    reported_at: Mapped[datetime | None] = mapped_column(UtcDateTime)


class SubjectRow(Base):
    """A pseudonymous subject: a code such as ``S-017``, never a name."""

    __tablename__ = "subjects"

    id: Mapped[int] = mapped_column(primary_key=True)
    code: Mapped[str] = mapped_column(String(64), unique=True)
    exo_model: Mapped[str] = mapped_column(String(32))
    height_cm: Mapped[float | None] = mapped_column(Float)
    weight_kg: Mapped[float | None] = mapped_column(Float)
    notes: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    # When the code last changed (a device's documents are issued no earlier: migration 0010).
    code_changed_at: Mapped[datetime | None] = mapped_column(UtcDateTime)


class DeviceRow(Base):
    """An exoskeleton computer; only the hash of its bearer token is stored."""

    __tablename__ = "devices"

    id: Mapped[int] = mapped_column(primary_key=True)
    serial: Mapped[str] = mapped_column(String(64), unique=True)
    exo_model: Mapped[str] = mapped_column(String(32))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    token_rotated_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    last_seen_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    reported: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)


class VisitSessionRow(Base):
    """One visit of a subject with one device (the API calls it a session)."""

    __tablename__ = "sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"), index=True)
    device_id: Mapped[int | None] = mapped_column(ForeignKey("devices.id"), index=True)
    created_by: Mapped[int] = mapped_column(ForeignKey("users.id"))
    started_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(UtcDateTime)

    subject: Mapped[SubjectRow] = relationship(lazy="raise")
    device: Mapped[DeviceRow | None] = relationship(lazy="raise")


class TrialRow(Base):
    """One recording: streamed by a device or imported from a trial file."""

    __tablename__ = "trials"
    __table_args__ = (
        CheckConstraint(_in("status", ("recording", "stopped", "imported")), name="status"),
        UniqueConstraint("session_id", "number", name="uq_trials_session_number"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), index=True)
    number: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16))
    sample_rate_hz: Mapped[float | None] = mapped_column(Float)
    name: Mapped[str | None] = mapped_column(String(255))
    file_metadata: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    label_revision: Mapped[int] = mapped_column(Integer, default=0)
    started_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    stopped_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    # The observer said the trial's labels are complete (a personalization run steps on it).
    labels_done_at: Mapped[datetime | None] = mapped_column(UtcDateTime)

    session: Mapped[VisitSessionRow] = relationship(lazy="raise")


class SampleChunkRow(Base):
    """Samples of one trial, one chunk per device upload: compressed float32 columns."""

    __tablename__ = "sample_chunks"
    __table_args__ = (UniqueConstraint("trial_id", "seq", name="uq_sample_chunks_trial_seq"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"), index=True)
    seq: Mapped[int] = mapped_column(Integer)
    t0_s: Mapped[float] = mapped_column(Float)
    sample_rate_hz: Mapped[float] = mapped_column(Float)
    n_samples: Mapped[int] = mapped_column(Integer)
    columns: Mapped[list[str]] = mapped_column(JSON)
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    content_hash: Mapped[str] = mapped_column(String(64))
    received_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    # What the device reported was in force for this chunk (migration 0013): the set's id,
    # the document hash, and whether it was a single-trial (exploration) document; null for
    # chunks of devices that do not report it, and for imported chunks.
    thresholds_in_force: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class LabelRow(Base):
    """An observer's ground-truth mode change; ``t_s`` (corrected) is what evaluation uses."""

    __tablename__ = "labels"
    __table_args__ = (UniqueConstraint("trial_id", "client_id", name="uq_labels_trial_client"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"), index=True)
    client_id: Mapped[str] = mapped_column(String(64))
    mode: Mapped[str] = mapped_column(String(16))
    pressed_t_s: Mapped[float] = mapped_column(Float)
    latency_correction_s: Mapped[float] = mapped_column(Float, default=0.0)
    t_s: Mapped[float] = mapped_column(Float)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    deleted_at: Mapped[datetime | None] = mapped_column(UtcDateTime)


class LabelEditRow(Base):
    """Edit history of labels: what changed, by whom, when."""

    __tablename__ = "label_edits"

    id: Mapped[int] = mapped_column(primary_key=True)
    label_id: Mapped[int] = mapped_column(ForeignKey("labels.id", ondelete="CASCADE"), index=True)
    actor_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    before: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    after: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class ThresholdSetRow(Base):
    """A versioned threshold set of a subject; immutable once approved."""

    __tablename__ = "threshold_sets"
    __table_args__ = (
        CheckConstraint(_in("status", THRESHOLD_STATUSES), name="status"),
        UniqueConstraint("subject_id", "version", name="uq_threshold_sets_subject_version"),
        # At most one approved set per subject, whatever races past the service (migration 0007).
        Index(
            "uq_threshold_sets_one_approved",
            "subject_id",
            unique=True,
            sqlite_where=text("status = 'approved'"),
            postgresql_where=text("status = 'approved'"),
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16))
    document: Mapped[dict[str, Any]] = mapped_column(JSON)
    source_method: Mapped[str] = mapped_column(String(16))
    tuning_job_id: Mapped[int | None] = mapped_column(ForeignKey("tuning_jobs.id"))
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    decided_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    decided_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    # Text: an approval despite the verdict adds each phrase it is approved despite.
    decision_meaning: Mapped[str | None] = mapped_column(Text)


class TuningJobRow(Base):
    """A tuning run; the database is its state (progress, BO history, heartbeat)."""

    __tablename__ = "tuning_jobs"
    __table_args__ = (CheckConstraint(_in("status", JOB_STATUSES), name="status"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"), index=True)
    method: Mapped[str] = mapped_column(String(8))
    pair: Mapped[str] = mapped_column(String(16))
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)  # queue depth
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    label_revisions: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # trial id → fingerprint of its labels as the job read them (``jobs.label_fingerprints``);
    # null for jobs that ran before migration 0014 (their staleness is by revision).
    label_fingerprints: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    stale: Mapped[bool] = mapped_column(Boolean, default=False)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UtcDateTime)


class BoObservationRow(Base):
    """One BO evaluation, stored as it happens, so a restarted job resumes by replaying tell."""

    __tablename__ = "bo_observations"
    __table_args__ = (
        UniqueConstraint("job_id", "iteration", name="uq_bo_observations_job_iteration"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int] = mapped_column(
        ForeignKey("tuning_jobs.id", ondelete="CASCADE"), index=True
    )
    iteration: Mapped[int] = mapped_column(Integer)
    x: Mapped[list[float]] = mapped_column(JSON)
    y: Mapped[float] = mapped_column(Float)
    source: Mapped[str] = mapped_column(String(16))
    # The pair this evaluation tuned: a job of pair "all" tunes three, one after another
    # (its iterations are numbered across them). Null only in rows older than 0003.
    pair: Mapped[str | None] = mapped_column(String(16), nullable=True, default=None)


class AuditEventRow(Base):
    """Append-only, hash-chained audit log: each entry carries the hash of the previous one."""

    __tablename__ = "audit_events"
    # The audit list filters by entity (GET /audit?entity_type=…&entity_id=…).
    __table_args__ = (Index("ix_audit_events_entity", "entity_type", "entity_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    actor: Mapped[str] = mapped_column(String(128))
    action: Mapped[str] = mapped_column(String(64))
    entity_type: Mapped[str] = mapped_column(String(32))
    entity_id: Mapped[str | None] = mapped_column(String(64))
    before: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    after: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    prev_hash: Mapped[str] = mapped_column(String(64))
    hash: Mapped[str] = mapped_column(String(64), unique=True)


class PersonalizationRunRow(Base):
    """Tuning during a session: a step per trial whose labels are done (docs/personalization.md).

    At most one active run per session. Each step is a tuning job over every labelled trial
    of the subject so far; BO continues from the previous step's points, re-evaluated on the
    grown data. ``candidate_set_id``: the newest step's proposed set, evaluated in shadow on
    every new trial while the device keeps its approved set.
    """

    __tablename__ = "personalization_runs"
    __table_args__ = (
        CheckConstraint(_in("status", RUN_STATUSES), name="status"),
        CheckConstraint(
            f"end_reason IS NULL OR {_in('end_reason', RUN_END_REASONS)}", name="end_reason"
        ),
        Index(
            "uq_personalization_runs_one_active",
            "session_id",
            unique=True,
            sqlite_where=text("status = 'active'"),
            postgresql_where=text("status = 'active'"),
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), index=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"), index=True)
    method: Mapped[str] = mapped_column(String(8))
    pairs: Mapped[list[str]] = mapped_column(JSON)
    budget_per_pair: Mapped[int] = mapped_column(Integer)  # evaluations per pair, whole run
    step_iterations: Mapped[int] = mapped_column(Integer)  # new evaluations per pair per step
    quiet_s: Mapped[float] = mapped_column(Float)  # stopped this long, no label change: done
    status: Mapped[str] = mapped_column(String(16), default="active")
    end_reason: Mapped[str | None] = mapped_column(String(16))
    candidate_set_id: Mapped[int | None] = mapped_column(ForeignKey("threshold_sets.id"))
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    ended_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    ended_at: Mapped[datetime | None] = mapped_column(UtcDateTime)


class PersonalizationStepRow(Base):
    """One step of a run: the tuning job over the labelled trials so far, and its candidate."""

    __tablename__ = "personalization_steps"
    __table_args__ = (UniqueConstraint("run_id", "number", name="uq_personalization_steps_number"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(
        ForeignKey("personalization_runs.id", ondelete="CASCADE"), index=True
    )
    number: Mapped[int] = mapped_column(Integer)  # 1, 2, ... in the run
    job_id: Mapped[int | None] = mapped_column(ForeignKey("tuning_jobs.id"), index=True)
    trial_ids: Mapped[list[int]] = mapped_column(JSON)  # trained on, in protocol order
    label_revisions: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    threshold_set_id: Mapped[int | None] = mapped_column(ForeignKey("threshold_sets.id"))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)


class ShadowScoreRow(Base):
    """How one set did on one trial of a run against the observer's labels (the scoreboard).

    ``role`` approved: the subject's approved set (what the device runs); candidate: a
    step's proposed set, replayed in shadow. ``set_key`` names the set (``set:<id>``, or
    ``defaults`` for a subject without a set), so every candidate keeps its own row per trial.
    """

    __tablename__ = "shadow_scores"
    __table_args__ = (
        CheckConstraint(_in("role", SHADOW_ROLES), name="role"),
        UniqueConstraint("run_id", "trial_id", "set_key", name="uq_shadow_scores_run_trial_set"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(
        ForeignKey("personalization_runs.id", ondelete="CASCADE"), index=True
    )
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"), index=True)
    role: Mapped[str] = mapped_column(String(16))
    set_key: Mapped[str] = mapped_column(String(32))
    threshold_set_id: Mapped[int | None] = mapped_column(ForeignKey("threshold_sets.id"))
    trained_on: Mapped[bool] = mapped_column(Boolean, default=False)  # the set saw this trial
    scores: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    label_revision: Mapped[int] = mapped_column(Integer, default=0)
    n_samples: Mapped[int] = mapped_column(Integer, default=0)
    updated_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)


class ExplorationGrantRow(Base):
    """A proposed set signed for one exploration trial only (docs/personalization.md).

    Granted for a session's *next* trial (``pending``); bound to that trial when it starts
    (``in_force``, ``trial_id`` and the signed single-trial ``document`` set); ended by the
    trial's stop (``done``), a clinician (``revoked``, also when its set is rejected) or its
    time limit, the session's end or a change of the subject's approved set (``expired``). At
    most one pending grant per session, one grant per trial. ``approved_set_id`` is the set
    approved when it was signed (null: the defaults); it binds only while that is still so,
    and only before ``bind_before``.
    """

    __tablename__ = "exploration_grants"
    __table_args__ = (
        CheckConstraint(_in("status", GRANT_STATUSES), name="status"),
        CheckConstraint("max_duration_s BETWEEN 10 AND 900", name="max_duration_s"),
        Index(
            "uq_exploration_grants_one_pending",
            "session_id",
            unique=True,
            sqlite_where=text("status = 'pending'"),
            postgresql_where=text("status = 'pending'"),
        ),
        UniqueConstraint("trial_id", name="uq_exploration_grants_trial"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    threshold_set_id: Mapped[int] = mapped_column(ForeignKey("threshold_sets.id"), index=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), index=True)
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id"))
    status: Mapped[str] = mapped_column(String(16), default="pending")
    max_duration_s: Mapped[int] = mapped_column(Integer)
    granted_by: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    granted_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utcnow)
    approved_set_id: Mapped[int | None] = mapped_column(ForeignKey("threshold_sets.id"))
    bind_before: Mapped[datetime] = mapped_column(UtcDateTime)
    started_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    ended_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    end_reason: Mapped[str | None] = mapped_column(String(255))
    document: Mapped[dict[str, Any] | None] = mapped_column(JSON)
