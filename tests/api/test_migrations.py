"""The migrations: empty → head → base → head on SQLite and PostgreSQL, and they build
exactly the schema the models declare (a model change without its migration fails here)."""

from __future__ import annotations

import logging
from typing import Any

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, select
from sqlalchemy.exc import IntegrityError

from exotune.server.db.base import Base
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import alembic_config, current_revision, head_revision, upgrade
from exotune.server.db.models import ThresholdSetRow, TrialRow, VisitSessionRow
from exotune.server.settings import Settings

from .factories import make_subject, make_user


def _downgrade(engine: Any, revision: str) -> None:
    cfg = alembic_config()
    with engine.begin() as connection:
        cfg.attributes["connection"] = connection
        command.downgrade(cfg, revision)


def _tables(engine: Any) -> set[str]:
    return set(inspect(engine).get_table_names()) - {"alembic_version"}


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


def test_0005_clears_the_file_names_of_imported_trials(settings: Settings) -> None:
    engine = make_engine(settings)
    try:
        upgrade(engine, "0004")  # the schema is the same; only the data changes
        with transaction(session_factory(engine)) as s:
            user = make_user(s)
            visit = VisitSessionRow(subject_id=make_subject(s).id, created_by=user.id)
            s.add(visit)
            s.flush()
            for number, (status, name) in enumerate(
                [("imported", "Mueller_Hans_walk1.csv"), ("recording", "kept")], start=1
            ):
                s.add(TrialRow(session_id=visit.id, number=number, status=status, name=name))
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
            subject = make_subject(s)
            s.add(
                ThresholdSetRow(
                    subject_id=subject.id,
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
            doubled, single = make_subject(s), make_subject(s)
            for subject, version in ((doubled, 1), (doubled, 2), (single, 1)):
                s.add(
                    ThresholdSetRow(
                        subject_id=subject.id,
                        version=version,
                        status="approved",
                        document={},
                        source_method="manual",
                        metrics={},
                    )
                )
            ids = (doubled.id, single.id)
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
