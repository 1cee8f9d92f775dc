"""The migrations: empty → head → base → head on SQLite and PostgreSQL, and they build
exactly the schema the models declare (a model change without its migration fails here)."""

from __future__ import annotations

import logging
from typing import Any

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import JSON, Boolean, column, insert, inspect, select, table
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from exotune.server.db.base import Base, UtcDateTime, utcnow
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import alembic_config, current_revision, head_revision, upgrade
from exotune.server.db.models import (
    ExplorationGrantRow,
    SampleChunkRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    UserRow,
    VisitSessionRow,
)
from exotune.server.settings import Settings

from .factories import make_user


def _downgrade(engine: Any, revision: str) -> None:
    cfg = alembic_config()
    with engine.begin() as connection:
        cfg.attributes["connection"] = connection
        command.downgrade(cfg, revision)


def _tables(engine: Any) -> set[str]:
    return set(inspect(engine).get_table_names()) - {"alembic_version"}


# The users table as migrations before 0009 made it (the model has columns 0009 adds).
_USERS_BEFORE_0009 = table(
    "users",
    column("id"),
    column("email"),
    column("password_hash"),
    column("role"),
    column("active", Boolean()),
    column("created_at", UtcDateTime()),
)


def _user_before_0009(s: Session, email: str = "old@clinic.example") -> int:
    """A user row written by a server before migration 0009; returns its id."""
    values = {"email": email, "password_hash": "x", "role": "observer", "active": True}
    statement = insert(_USERS_BEFORE_0009).values(**values, created_at=utcnow())
    return int(s.execute(statement.returning(_USERS_BEFORE_0009.c.id)).scalar_one())


def test_empty_to_head_to_base_to_head(settings: Settings) -> None:
    engine = make_engine(settings)
    try:
        assert _tables(engine) == set()
        upgrade(engine)
        assert current_revision(engine) == head_revision()
        assert _tables(engine) == set(Base.metadata.tables)
        _downgrade(engine, "base")
        assert current_revision(engine) is None
        assert _tables(engine) == set()
        upgrade(engine)
        assert current_revision(engine) == head_revision()
        assert _tables(engine) == set(Base.metadata.tables)
    finally:
        engine.dispose()


def test_reading_the_revision_logs_nothing(
    settings: Settings, caplog: pytest.LogCaptureFixture
) -> None:
    """/readyz reads it on every health check: no alembic lines in the server's log."""
    engine = make_engine(settings)
    try:
        upgrade(engine)
        caplog.clear()
        with caplog.at_level(logging.DEBUG):
            assert current_revision(engine) == head_revision()
        assert [r.getMessage() for r in caplog.records if r.name.startswith("alembic")] == []
    finally:
        engine.dispose()


# The subjects table as migrations before 0010 made it (the model has code_changed_at).
_SUBJECTS_BEFORE_0010 = table(
    "subjects", column("id"), column("code"), column("exo_model"), column("created_at")
)
_codes = iter(range(1, 10_000))
_TRIALS_BEFORE_0012 = table(
    "trials",
    column("session_id"),
    column("number"),
    column("status"),
    column("name"),
    column("file_metadata", JSON()),
    column("label_revision"),
    column("started_at", UtcDateTime()),
)


def _subject_before_0010(s: Session) -> int:
    """A subject row written by a server before migration 0010; returns its id."""
    values = {"code": f"S-OLD-{next(_codes)}", "exo_model": "ewalk", "created_at": utcnow()}
    statement = insert(_SUBJECTS_BEFORE_0010).values(**values)
    return int(s.execute(statement.returning(_SUBJECTS_BEFORE_0010.c.id)).scalar_one())


def test_0005_clears_the_file_names_of_imported_trials(settings: Settings) -> None:
    engine = make_engine(settings)
    try:
        upgrade(engine, "0004")  # the schema is the same; only the data changes
        with transaction(session_factory(engine)) as s:
            visit = VisitSessionRow(
                subject_id=_subject_before_0010(s), created_by=_user_before_0009(s)
            )
            s.add(visit)
            s.flush()
            for number, (status, name) in enumerate(
                [("imported", "Mueller_Hans_walk1.csv"), ("recording", "kept")], start=1
            ):
                s.execute(
                    insert(_TRIALS_BEFORE_0012).values(
                        session_id=visit.id,
                        number=number,
                        status=status,
                        name=name,
                        file_metadata={},
                        label_revision=0,
                        started_at=utcnow(),
                    )
                )
        upgrade(engine)
        with transaction(session_factory(engine)) as s:
            names = s.execute(
                select(TrialRow.status, TrialRow.name).order_by(TrialRow.number)
            ).all()
        assert [tuple(row) for row in names] == [("imported", None), ("recording", "kept")]
    finally:
        engine.dispose()


def test_0006_keeps_every_meaning_and_takes_a_longer_one(settings: Settings) -> None:
    """An approval despite the verdict appends its regressions to the meaning (over 255 chars)."""
    engine = make_engine(settings)
    try:
        upgrade(engine, "0005")
        with transaction(session_factory(engine)) as s:
            s.add(
                ThresholdSetRow(
                    subject_id=_subject_before_0010(s),
                    version=1,
                    status="approved",
                    document={},
                    source_method="manual",
                    metrics={},
                    decision_meaning="approved for use",
                )
            )
        upgrade(engine)
        longer = "approved for use; approved despite: " + "; ".join(
            ["adds 19 false switch(es) (0.00 → 6.43 per minute)"] * 8
        )
        with transaction(session_factory(engine)) as s:
            (row,) = s.scalars(select(ThresholdSetRow))
            assert row.decision_meaning == "approved for use"
            row.decision_meaning = longer
        with transaction(session_factory(engine)) as s:
            assert s.scalars(select(ThresholdSetRow.decision_meaning)).one() == longer
        assert len(longer) > 255
    finally:
        engine.dispose()


def test_the_migrated_schema_is_the_models_schema(settings: Settings) -> None:
    engine = make_engine(settings)
    try:
        upgrade(engine)
        with engine.connect() as connection:
            context = MigrationContext.configure(
                connection, opts={"compare_type": True, "compare_server_default": False}
            )
            differences = compare_metadata(context, Base.metadata)
        assert differences == [], f"models and migrations disagree: {differences}"
    finally:
        engine.dispose()


def test_0007_keeps_the_newest_approved_set_and_refuses_a_second(settings: Settings) -> None:
    """Two approved sets of one subject (the race of issue 17): the older is superseded."""
    engine = make_engine(settings)
    try:
        upgrade(engine, "0006")
        with transaction(session_factory(engine)) as s:
            doubled, single = _subject_before_0010(s), _subject_before_0010(s)
            for subject_id, version in ((doubled, 1), (doubled, 2), (single, 1)):
                s.add(
                    ThresholdSetRow(
                        subject_id=subject_id,
                        version=version,
                        status="approved",
                        document={},
                        source_method="manual",
                        metrics={},
                    )
                )
            ids = (doubled, single)
        upgrade(engine)
        with transaction(session_factory(engine)) as s:
            rows = s.execute(
                select(
                    ThresholdSetRow.subject_id, ThresholdSetRow.version, ThresholdSetRow.status
                ).order_by(ThresholdSetRow.subject_id, ThresholdSetRow.version)
            ).all()
        assert [tuple(r) for r in rows] == [
            (ids[0], 1, "superseded"),
            (ids[0], 2, "approved"),
            (ids[1], 1, "approved"),
        ]
        with pytest.raises(IntegrityError), transaction(session_factory(engine)) as s:
            s.add(
                ThresholdSetRow(
                    subject_id=ids[1], version=2, status="approved", document={},
                    source_method="manual", metrics={},
                )
            )  # fmt: skip
    finally:
        engine.dispose()


def test_0009_dates_every_password_from_its_account_and_sets_no_change_due(
    settings: Settings,
) -> None:
    """Accounts made before 0009 set their password when created; none must change it."""
    engine = make_engine(settings)
    try:
        upgrade(engine, "0007")
        with transaction(session_factory(engine)) as s:
            user_id = _user_before_0009(s)
        upgrade(engine)
        with transaction(session_factory(engine)) as s:
            user = s.get_one(UserRow, user_id)
            assert user.password_changed_at == user.created_at
            assert user.must_change_password is False
            fresh = make_user(s)
            assert fresh.password_changed_at is not None
            assert fresh.must_change_password is False
    finally:
        engine.dispose()


def test_0010_leaves_existing_subjects_without_a_code_change(settings: Settings) -> None:
    """Subjects from before 0010 have no recorded rename: their documents keep issued_at."""
    engine = make_engine(settings)
    try:
        upgrade(engine, "0009")
        with transaction(session_factory(engine)) as s:
            subject_id = _subject_before_0010(s)
        upgrade(engine)
        with transaction(session_factory(engine)) as s:
            assert s.get_one(SubjectRow, subject_id).code_changed_at is None
        _downgrade(engine, "0009")
        assert "code_changed_at" not in {c["name"] for c in inspect(engine).get_columns("subjects")}
    finally:
        engine.dispose()


_CHUNKS_BEFORE_0013 = table(
    "sample_chunks",
    column("trial_id"),
    column("seq"),
    column("t0_s"),
    column("sample_rate_hz"),
    column("n_samples"),
    column("columns", JSON()),
    column("payload"),
    column("content_hash"),
    column("received_at", UtcDateTime()),
)


def test_0013_keeps_older_chunks_with_nothing_reported_in_force(settings: Settings) -> None:
    """Chunks stored before 0013 keep their values; what was in force is unknown (null)."""
    engine = make_engine(settings)
    try:
        upgrade(engine, "0012")
        with transaction(session_factory(engine)) as s:
            visit = VisitSessionRow(
                subject_id=_subject_before_0010(s), created_by=_user_before_0009(s)
            )
            s.add(visit)
            s.flush()
            trial_id = s.execute(
                insert(_TRIALS_BEFORE_0012)
                .values(
                    session_id=visit.id,
                    number=1,
                    status="stopped",
                    name=None,
                    file_metadata={},
                    label_revision=0,
                    started_at=utcnow(),
                )
                .returning(column("id"))
            ).scalar_one()
            s.execute(
                insert(_CHUNKS_BEFORE_0013).values(
                    trial_id=trial_id,
                    seq=0,
                    t0_s=1.5,
                    sample_rate_hz=100.0,
                    n_samples=2,
                    columns=["thigh_angle_deg", "grf"],
                    payload=b"x",
                    content_hash="a" * 64,
                    received_at=utcnow(),
                )
            )
        upgrade(engine)
        with transaction(session_factory(engine)) as s:
            stored = s.execute(
                select(SampleChunkRow.t0_s, SampleChunkRow.thresholds_in_force)
            ).one()
            assert tuple(stored) == (1.5, None)
            assert s.scalars(select(ExplorationGrantRow)).all() == []
        _downgrade(engine, "0012")
        names = {c["name"] for c in inspect(engine).get_columns("sample_chunks")}
        assert "thresholds_in_force" not in names
        assert "exploration_grants" not in inspect(engine).get_table_names()
    finally:
        engine.dispose()
