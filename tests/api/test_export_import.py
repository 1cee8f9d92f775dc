"""``exotune export`` / ``import``: a subject built on SQLite travels to SQLite and PostgreSQL.

The source is made through the services (two imported simulated trials of an outlier, label
edits, a BO job run by the real runner, its offered set approved, and a second BO job whose set
is not offered and stays proposed); the zip goes through the CLI.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker
from typer.testing import CliRunner

from exotune.cli import app
from exotune.core.trialio import format_trial
from exotune.core.types import Mode
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import (
    LabelRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
    VisitSessionRow,
)
from exotune.server.jobs.runner import run_job
from exotune.server.schemas.devices import DeviceCreate
from exotune.server.schemas.jobs import TuningJobCreate
from exotune.server.schemas.labels import LabelCreate, LabelUpdate
from exotune.server.schemas.subjects import SubjectCreate
from exotune.server.schemas.trials import SessionCreate
from exotune.server.services import labels as label_service
from exotune.server.services.approvals import approve
from exotune.server.services.audit import list_events, verify_chain
from exotune.server.services.devices import create_device
from exotune.server.services.evaluation import evaluate_trial
from exotune.server.services.jobs import create_job, is_stale, observations
from exotune.server.services.samples import load_samples
from exotune.server.services.sessions import create_session, start_trial
from exotune.server.services.subjects import create_subject
from exotune.server.services.threshold_sets import list_sets
from exotune.server.services.trial_import import import_trial
from exotune.server.services.users import create_user
from exotune.server.settings import Settings

from .test_tuning_flow import outlier_trials
from .trialdata import for_subject

CODE = "EXP-001"
PASSWORD = "correct horse battery"
CLINICIAN = "clinician@example.org"
OBSERVER = "observer@example.org"  # has no account in the target database
runner = CliRunner()


@dataclass(frozen=True)
class Source:
    settings: Settings
    zip_path: Path


def _env(settings: Settings) -> dict[str, str]:
    env = {"EXOTUNE_DATA_DIR": str(settings.data_dir)}
    if settings.database_url:
        env["EXOTUNE_DATABASE_URL"] = settings.database_url
    return env


def cli(settings: Settings, *args: str | Path) -> tuple[int, str, str]:
    result = runner.invoke(app, [str(a) for a in args], env=_env(settings))
    return result.exit_code, result.stdout, result.stderr


def _sessions(settings: Settings) -> tuple[Any, sessionmaker[Session]]:
    engine = make_engine(settings)
    upgrade(engine)
    return engine, session_factory(engine)


def _build(settings: Settings) -> None:
    engine, sessions = _sessions(settings)
    with transaction(sessions) as s:
        clinician = create_user(s, email=CLINICIAN, role="clinician", password=PASSWORD, actor="t")
        observer = create_user(s, email=OBSERVER, role="observer", password=PASSWORD, actor="t")
        device, _ = create_device(
            s, device_in=DeviceCreate(serial="EXO-X1", exo_model="ewalk"), actor="t"
        )
        subject = create_subject(
            s, subject_in=SubjectCreate(code=CODE, exo_model="ewalk", notes="simulated"), actor="t"
        )
        visit = create_session(
            s,
            session_in=SessionCreate(subject_id=subject.id, device_id=device.id),
            user_id=clinician.id,
            actor=CLINICIAN,
        )
        trials = [
            import_trial(
                s,
                session_id=visit.id,
                data=format_trial(for_subject(trial, CODE)).encode(),
                filename=f"t{n}.csv",
                user_id=clinician.id,
                actor=CLINICIAN,
            )
            for n, trial in enumerate(outlier_trials()[:2], start=1)
        ]
        first = label_service.list_labels(s, trial_id=trials[0].id)
        label_service.update_label(
            s,
            label_id=first[1].id,
            changes=LabelUpdate(t_s=first[1].pressed_t_s + 0.05),
            user_id=observer.id,
            actor=OBSERVER,
        )
        label_service.delete_label(s, label_id=first[2].id, user_id=observer.id, actor=OBSERVER)
        extra, _ = label_service.create_label(
            s,
            trial_id=trials[0].id,
            label_in=LabelCreate(
                client_id="obs-1", mode=Mode.WALK, t_s=0.5, latency_correction_s=0.25
            ),
            user_id=observer.id,
            actor=OBSERVER,
        )
        job = create_job(
            s,
            subject_id=subject.id,
            job_in=TuningJobCreate(method="bo", pair="W-SD", iterations=3),
            user=clinician,
        )
        job_id, subject_id = job.id, subject.id
        first_id, second_id = trials[0].id, trials[1].id
    run_job(settings, job_id)
    with transaction(sessions) as s:
        (proposed,) = list_sets(s, subject_id=subject_id)
        assert proposed.metrics["offered"] is True, proposed.metrics
        user = s.scalar(select(type(clinician)).where(type(clinician).email == CLINICIAN))
        assert user is not None
        approve(
            s,
            set_id=proposed.id,
            user=user,
            password=PASSWORD,
            meaning="reviewed",
            if_match=1,
            allow_self_approval=True,
        )
        bo = create_job(
            s,
            subject_id=subject_id,
            job_in=TuningJobCreate(
                method="bo",
                pair="W-SD",
                iterations=3,
                train_trial_ids=[first_id],
                eval_trial_ids=[second_id],
            ),
            user=user,
        )
        bo_id = bo.id
    run_job(settings, bo_id)  # its observations travel too; its set stays proposed
    with transaction(sessions) as s:  # not offered (no better on trial 2): its verdict travels
        newest = list_sets(s, subject_id=subject_id)[0]
        assert (newest.status, newest.metrics["offered"]) == ("proposed", False), newest.metrics
    engine.dispose()


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Source:
    """A SQLite database with one subject, and its export."""
    root = tmp_path_factory.mktemp("export")
    settings = Settings(data_dir=root / "data")
    _build(settings)
    zip_path = root / f"{CODE}.zip"
    code, stdout, stderr = cli(settings, "export", "--subject", CODE, "--out", zip_path)
    assert code == 0, stderr
    assert f"exported subject {CODE}" in stdout
    return Source(settings, zip_path)


def _state(settings: Settings) -> dict[str, Any]:
    """What must be equal on both sides: samples, labels with history, sets, evaluation."""
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        subject = s.scalars(select(SubjectRow).where(SubjectRow.code == CODE)).one()
        trials = list(
            s.scalars(
                select(TrialRow)
                .join(VisitSessionRow, VisitSessionRow.id == TrialRow.session_id)
                .where(VisitSessionRow.subject_id == subject.id)
                .order_by(TrialRow.number)
            )
        )
        samples = [load_samples(s, trial=t) for t in trials]
        numbers = {t.id: t.number for t in trials}
        labels = []
        for t in trials:
            for label in label_service.list_labels(s, trial_id=t.id, include_deleted=True):
                history = label_service.label_history(s, label_id=label.id)
                labels.append(
                    (
                        t.number,
                        label.client_id,
                        label.mode,
                        label.pressed_t_s,
                        label.latency_correction_s,
                        label.t_s,
                        label.deleted_at,
                        [(h["action"], h["actor_email"], h["at"], _norm(h, t.id)) for h in history],
                    )
                )
        # What the set is travels; its decision does not (imported sets are proposals,
        # tests/api/test_bundle_trust.py): status and decision are compared in the test.
        sets = [
            (r.version, r.document, r.source_method, r.tuning_job_id is not None,
             {k: v for k, v in r.metrics.items() if k != "imported"})
            for r in list_sets(s, subject_id=subject.id)
        ]  # fmt: skip
        decisions = [
            (r.version, r.status, r.decision_meaning, r.decided_at, r.metrics.get("imported"))
            for r in list_sets(s, subject_id=subject.id)
        ]
        first = next(r.id for r in list_sets(s, subject_id=subject.id) if r.version == 1)
        report = evaluate_trial(s, trial_id=trials[0].id, threshold_set_id=first)
        report.pop("trial_id")
        report["threshold_set"].pop("id")
        for part in report["trials"]:
            part.pop("name")  # "trial <id>"
        jobs = [
            (
                j.method,
                j.pair,
                j.status,
                j.result,
                j.finished_at,
                j.progress,
                [numbers[i] for i in j.params.get("train_trial_ids") or []],
                [numbers[i] for i in j.params.get("eval_trial_ids") or []],
                {numbers[int(i)]: rev for i, rev in j.label_revisions.items()},
                is_stale(s, job=j),
            )
            for j in s.scalars(
                select(TuningJobRow)
                .where(TuningJobRow.subject_id == subject.id)
                .order_by(TuningJobRow.id)
            )
        ]
        trace = [
            [(o.iteration, o.x, o.y, o.source, o.pair) for o in observations(s, job_id=j.id)]
            for j in s.scalars(
                select(TuningJobRow)
                .where(TuningJobRow.subject_id == subject.id)
                .order_by(TuningJobRow.id)
            )
        ]
        chain = verify_chain(s)
    engine.dispose()
    return {"samples": samples, "labels": labels, "sets": sets, "decisions": decisions,
            "report": report,
            "jobs": jobs, "trace": trace, "chain_ok": chain.ok}  # fmt: skip


def _norm(edit: dict[str, Any], trial_id: int) -> dict[str, Any] | None:
    """A history entry's snapshot without its trial id, after checking it names this trial."""
    after = edit["after"]
    if after is None:
        return None
    assert after["trial_id"] == trial_id
    return {k: v for k, v in after.items() if k != "trial_id"}


def _target(settings: Settings) -> None:
    """The target knows the clinician but not the observer, nor the device."""
    engine, sessions = _sessions(settings)
    with transaction(sessions) as s:
        user = create_user(s, email=CLINICIAN, role="clinician", password=PASSWORD, actor="t")
        # Another subject first, so that the imported rows get other ids than in the source.
        other = create_subject(
            s, subject_in=SubjectCreate(code="OTHER", exo_model="ewalk"), actor="t"
        )
        visit = create_session(
            s, session_in=SessionCreate(subject_id=other.id), user_id=user.id, actor="t"
        )
        for _ in range(3):
            start_trial(s, session_id=visit.id, actor="t")
    engine.dispose()


def _rezip(path: Path, out: Path, change: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path) as archive:
        files = {info.filename: archive.read(info) for info in archive.infolist()}
    with zipfile.ZipFile(out, "w") as archive:
        for name, data in (files | change).items():
            archive.writestr(name, data)
    return out


def _subjects(settings: Settings) -> int:
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        count = s.scalar(select(func.count()).where(SubjectRow.code == CODE)) or 0
    engine.dispose()
    return count


def test_zip_layout(source: Source, tmp_path: Path) -> None:
    with zipfile.ZipFile(source.zip_path) as archive:
        names = set(archive.namelist())
        manifest = json.loads(archive.read("manifest.json"))
        header = archive.read("trials/1-1.csv").decode().splitlines()
    assert {"subject.json", "sessions.json", "labels.json", "threshold_sets.json"} <= names
    assert {"tuning_jobs.json", "audit.json", "trials/1-2.csv", "trials/1-1/chunk-0.bin"} <= names
    assert "manifest.sig" in names  # signed with the source's key (test_bundle_trust.py)
    assert set(manifest["sha256"]) == names - {"manifest.json", "manifest.sig"}
    assert manifest["format_version"] == 1
    assert manifest["subject"] == CODE
    assert manifest["counts"]["trials"] == 2
    assert manifest["counts"]["threshold_sets"] == 2
    assert "cannot be chain-verified" in manifest["audit_excerpt"]
    assert "time_s,thigh_angle_deg,grf" in next(x for x in header if not x.startswith("#"))
    code, _, stderr = cli(
        source.settings, "export", "--subject", "NOPE", "--out", tmp_path / "x.zip"
    )
    assert code == 2
    assert "There is no subject with the code 'NOPE'" in stderr
    code, _, stderr = cli(source.settings, "export", "--subject", CODE, "--out", source.zip_path)
    assert code == 2
    assert "exists already" in stderr


def test_round_trip(source: Source, settings: Settings) -> None:
    _target(settings)
    code, stdout, stderr = cli(settings, "import", source.zip_path)
    assert code == 0, stderr
    assert f"imported subject {CODE}" in stdout
    assert OBSERVER in stdout
    assert "EXO-X1" in stdout
    before, after = _state(source.settings), _state(settings)
    assert len(after["samples"]) == 2
    for a, b in zip(before["samples"], after["samples"], strict=True):
        assert a.keys() == b.keys()
        for name in a:
            assert np.array_equal(a[name], b[name]), name
    # The observer has no account in the target: the edits are there, without a user.
    unknown = [
        (
            *label[:7],
            [(a, None if by == OBSERVER else by, at, snap) for a, by, at, snap in label[7]],
        )
        for label in before["labels"]
    ]
    assert after["labels"] == unknown
    assert any(label[6] is not None for label in after["labels"])  # the deleted label came along
    assert after["sets"] == before["sets"]
    assert after["report"] == before["report"]
    assert after["jobs"] == before["jobs"]
    assert after["trace"] == before["trace"]
    assert after["jobs"][1][6:9] == ([1], [2], {1: 4, 2: 1})  # BO: trial 1 trains, 2 evaluates
    assert [len(t) for t in after["trace"]] == [3, 3]
    assert sorted((v[0], v[3]) for v in after["sets"]) == [(1, True), (2, True)]  # both from jobs
    # The verdict travels with the set: imported, it is still approved only despite it.
    assert sorted((v[0], v[4]["offered"]) for v in after["sets"]) == [(1, True), (2, False)]
    # The approved set of the source is a proposal here, its decision kept as information.
    (v2, v1) = before["decisions"]
    assert [d[:4] for d in after["decisions"]] == [
        (2, "proposed", None, None),
        (1, "proposed", None, None),
    ]
    assert v1[1] == "approved"
    origin = after["decisions"][1][4]
    assert origin["status"] == "approved"
    assert origin["decided_by"] == CLINICIAN
    assert origin["decision_meaning"] == v1[2]
    assert origin["decided_at"] == v1[3].isoformat()
    assert after["decisions"][0][4]["status"] == v2[1] == "proposed"
    assert after["chain_ok"]

    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        observer_labels = s.scalars(select(LabelRow).where(LabelRow.client_id == "obs-1")).one()
        assert observer_labels.created_by is None  # no account here: no user created
        (visit,) = s.scalars(
            select(VisitSessionRow).join(SubjectRow).where(SubjectRow.code == CODE)
        )
        assert visit.device_id is None
        (entry,) = list_events(s, action="subject.imported")
        assert entry.after is not None
        assert entry.after["unmatched_users"] == [OBSERVER]
        assert entry.after["unmatched_devices"] == ["EXO-X1"]
        assert len(entry.after["manifest_sha256"]) == 64
        assert s.scalar(select(func.count()).select_from(ThresholdSetRow)) == 2
        assert visit.id != 1  # the ids are the target's own
    engine.dispose()

    code, _, stderr = cli(settings, "import", source.zip_path)
    assert code == 2
    assert f"A subject with the code '{CODE}' exists already" in stderr
    assert stderr.count("\n") == 1


def test_refusals_write_nothing(source: Source, settings: Settings, tmp_path: Path) -> None:
    _target(settings)
    with zipfile.ZipFile(source.zip_path) as archive:
        csv = bytearray(archive.read("trials/1-1.csv"))
        manifest = json.loads(archive.read("manifest.json"))
    csv[-3] = ord("7") if csv[-3] != ord("7") else ord("8")
    tampered = _rezip(source.zip_path, tmp_path / "tampered.zip", {"trials/1-1.csv": bytes(csv)})
    code, _, stderr = cli(settings, "import", tampered)
    assert code == 2
    assert "error: The checksum of trials/1-1.csv does not match the manifest" in stderr

    future = json.dumps(manifest | {"format_version": 99}).encode()
    newer = _rezip(source.zip_path, tmp_path / "newer.zip", {"manifest.json": future})
    code, _, stderr = cli(settings, "import", newer)
    assert code == 2
    assert "format version 99" in stderr

    # A consistent manifest does not help a chunk whose values changed: its content hash refuses it.
    payload = zlib.compress(np.zeros(3000, dtype="<f4").tobytes())
    sums = manifest["sha256"] | {"trials/1-1/chunk-0.bin": hashlib.sha256(payload).hexdigest()}
    forged = _rezip(
        source.zip_path,
        tmp_path / "forged.zip",
        {
            "trials/1-1/chunk-0.bin": payload,
            "manifest.json": json.dumps(manifest | {"sha256": sums}).encode(),
        },
    )
    code, _, stderr = cli(settings, "import", forged)
    assert code == 2
    assert "trials/1-1/chunk-0.bin do not match its content_hash" in stderr

    code, _, stderr = cli(settings, "import", tmp_path / "absent.zip")
    assert code == 2
    assert "error:" in stderr
    assert _subjects(settings) == 0


def test_missing_session_creator_needs_as(source: Source, settings: Settings) -> None:
    """Without the creator's account the import is refused, whole; --as attributes it."""
    engine, sessions = _sessions(settings)
    with transaction(sessions) as s:
        create_user(s, email="admin@example.org", role="admin", password=PASSWORD, actor="t")
    engine.dispose()
    code, _, stderr = cli(settings, "import", source.zip_path)
    assert code == 2
    assert f"The creator of session 1 ({CLINICIAN})" in stderr
    assert _subjects(settings) == 0
    code, stdout, stderr = cli(settings, "import", source.zip_path, "--as", "admin@example.org")
    assert code == 0, stderr
    assert CLINICIAN in stdout
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        (entry,) = list_events(s, action="subject.imported")
        assert entry.actor == "admin@example.org"
        assert entry.after is not None
        assert entry.after["session_creators_attributed"] == {CLINICIAN: "admin@example.org"}
        assert verify_chain(s).ok
    engine.dispose()
