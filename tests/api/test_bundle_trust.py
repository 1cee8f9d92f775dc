"""``exotune import`` trusts nothing in the zip (issue 17, finding 3), on SQLite and PostgreSQL.

The zips are forged as an attacker would: documents changed, the manifest's SHA-256s
computed again (tests/bundles.py). Imported threshold sets become proposals of this
database, checked as ``POST /subjects/{id}/threshold-sets`` checks a proposal; every other
field is checked too, and a bad one is one ``error:`` line with nothing written.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from bundles import (
    CLINICIAN,
    CODE,
    FORMULA_NOTE,
    PASSWORD,
    Docs,
    build_source,
    forge,
    read_zip,
    replaced,
)
from exotune.cli import app
from exotune.core.types import ThresholdSet
from exotune.device.document import key_id
from exotune.device.state import load_public_key
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import (
    DeviceRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    VisitSessionRow,
)
from exotune.server.errors import ConflictError, InvalidInputError
from exotune.server.schemas.devices import DeviceCreate
from exotune.server.schemas.subjects import SubjectCreate
from exotune.server.schemas.trials import SessionCreate
from exotune.server.services.approvals import NotAcknowledgedError, approve
from exotune.server.services.archive_import import import_subject
from exotune.server.services.archive_signature import sign_manifest
from exotune.server.services.audit import list_events, verify_chain
from exotune.server.services.devices import create_device
from exotune.server.services.sessions import create_session
from exotune.server.services.signing import SigningKey, load_or_create
from exotune.server.services.subjects import create_subject
from exotune.server.services.threshold_sets import parse_document
from exotune.server.services.twin import current_session, desired_state
from exotune.server.services.users import create_user, get_by_email
from exotune.server.settings import Settings

HERE = "clinician@target.example"
SENDS = 8  # imports at once
GHOST = "chief@nowhere.example"  # signs nothing anywhere
runner = CliRunner()


def cli(settings: Settings, *args: str | Path) -> tuple[int, str, str]:
    env = {"EXOTUNE_DATA_DIR": str(settings.data_dir)}
    if settings.database_url:
        env["EXOTUNE_DATABASE_URL"] = settings.database_url
    result = runner.invoke(app, [str(a) for a in args], env=env)
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The zip of the source's subject (SQLite), signed; its public key in ``source-key.pem``
    beside it."""
    root = tmp_path_factory.mktemp("bundle")
    settings = Settings(data_dir=root / "data")
    build_source(settings)
    out = root / f"{CODE}.zip"
    code, stdout, stderr = cli(settings, "export", "--subject", CODE, "--out", out)
    assert code == 0, stderr
    key = load_or_create(settings.effective_signing_key_file)
    assert f"signed with key {key.key_id}" in stdout
    (root / "source-key.pem").write_text(key.public_info()["pem"])
    return out


def _target(settings: Settings) -> None:
    """A clinician of this database (not the source's) and a registered eWALK device."""
    engine = make_engine(settings)
    upgrade(engine)
    with transaction(session_factory(engine)) as s:
        create_user(s, email=HERE, role="clinician", password=PASSWORD, actor="t")
        create_user(s, email=CLINICIAN, role="clinician", password=PASSWORD, actor="t")
        create_device(s, device_in=DeviceCreate(serial="EXO-T1", exo_model="ewalk"), actor="t")
    engine.dispose()


def _import(settings: Settings, path: Path) -> tuple[int, str, str]:
    return cli(settings, "import", path, "--as", HERE)


def _nothing_written(settings: Settings) -> None:
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        for model in (SubjectRow, VisitSessionRow, TrialRow, ThresholdSetRow):
            assert s.scalar(select(func.count()).select_from(model)) == 0, model.__tablename__
        assert list_events(s, action="subject.imported") == []
    engine.dispose()


def _refused(settings: Settings, path: Path) -> str:
    """The one error line of a refused import, after checking nothing was written."""
    code, _, stderr = _import(settings, path)
    assert code == 2, stderr
    assert stderr.startswith("error: ")
    assert stderr.count("\n") == 1, stderr
    _nothing_written(settings)
    return stderr


def _desired(settings: Settings) -> dict[str, Any] | None:
    """What the device twin serves EXO-T1 once a session puts it on the imported subject."""
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        device = s.scalars(select(DeviceRow).where(DeviceRow.serial == "EXO-T1")).one()
        subject = s.scalars(select(SubjectRow).where(SubjectRow.code == CODE)).one()
        user = get_by_email(s, HERE)
        assert user is not None
        if current_session(s, device_id=device.id) is None:
            create_session(
                s,
                session_in=SessionCreate(subject_id=subject.id, device_id=device.id),
                user_id=user.id,
                actor=HERE,
            )
        key = load_or_create(settings.effective_signing_key_file)
        document: dict[str, Any] | None = desired_state(s, device=device, key=key).body[
            "threshold_set"
        ]
    engine.dispose()
    return document


def _defaults_only(document: dict[str, Any] | None) -> bool:
    """The twin serves the exoskeleton's Table I defaults (version 0), no set of the zip."""
    return document is not None and (document["version"], document["threshold_set_id"]) == (0, None)


def _sets(settings: Settings) -> list[ThresholdSetRow]:
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        rows = list(s.scalars(select(ThresholdSetRow).order_by(ThresholdSetRow.version)))
        s.expunge_all()
    engine.dispose()
    return rows


def test_imported_sets_are_proposals_here(source: Path, settings: Settings) -> None:
    """The source's approved set arrives proposed, its approval kept as information only."""
    _target(settings)
    code, stdout, stderr = _import(settings, source)
    assert code == 0, stderr
    assert "2 threshold sets (proposed here" in stdout
    sets = _sets(settings)
    assert [(r.version, r.status) for r in sets] == [(1, "proposed"), (2, "proposed")]
    assert all(r.decided_by is None and r.decided_at is None for r in sets)
    assert all(r.decision_meaning is None for r in sets)
    origin = sets[0].metrics["imported"]
    assert origin["status"] == "approved"
    assert origin["decided_by"] == CLINICIAN  # has an account here too: still not an approval
    # approved at the source despite its verdict (issue 16: manual sets are judged too)
    assert origin["decision_meaning"] == (
        "reviewed; approved despite: on the subject's labelled trials it changes nothing"
    )
    assert origin["decided_at"] is not None
    assert len(origin["manifest_sha256"]) == 64
    assert sets[1].metrics["imported"]["status"] == "proposed"

    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        assert list_events(s, action="threshold_set.approved") == []
        imported = list_events(s, action="threshold_set.imported")
        assert sorted(e.entity_id or "" for e in imported) == sorted(str(r.id) for r in sets)
        assert {e.actor for e in imported} == {HERE}
        assert all(e.after is not None and e.after["status"] == "proposed" for e in imported)
        (entry,) = list_events(s, action="subject.imported")
        assert entry.after is not None
        assert entry.after["threshold_sets_proposed"] == [1, 2]
        assert verify_chain(s).ok
    engine.dispose()

    # Nothing approved here: no device gets these thresholds, only the signed defaults (v0).
    assert _defaults_only(_desired(settings))


def test_forged_approvals_are_signed_here_or_never(
    source: Path, settings: Settings, tmp_path: Path
) -> None:
    """Two sets claimed approved by someone with no account: neither reaches a device
    until a clinician of this database approves one (with their password, as usual)."""

    def two_approved(docs: Docs) -> None:
        for doc in docs["threshold_sets.json"]:
            doc |= {"status": "approved", "decided_by": GHOST, "decision_meaning": "approved"}

    _target(settings)
    code, _, stderr = _import(settings, forge(source, tmp_path / "f.zip", two_approved))
    assert code == 0, stderr
    sets = _sets(settings)
    assert [r.status for r in sets] == ["proposed", "proposed"]
    assert {r.metrics["imported"]["decided_by"] for r in sets} == {GHOST}
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        assert list_events(s, action="threshold_set.approved") == []
    engine.dispose()
    assert _defaults_only(_desired(settings))

    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        here = get_by_email(s, HERE)
        assert here is not None
        with pytest.raises(NotAcknowledgedError) as judged:  # judged here first (issue 16)
            approve(
                s,
                set_id=sets[1].id,
                user=here,
                password=PASSWORD,
                meaning="reviewed",
                if_match=2,
                allow_self_approval=True,
            )
    with transaction(session_factory(engine)) as s:
        here = get_by_email(s, HERE)
        assert here is not None
        approve(
            s,
            set_id=sets[1].id,
            user=here,
            password=PASSWORD,
            meaning="reviewed",
            if_match=2,
            allow_self_approval=True,
            approve_despite=judged.value.missing,
        )
    engine.dispose()
    document = _desired(settings)
    assert document is not None
    assert document["version"] == 2
    assert document["approved_by"] == HERE


def _with_document(document: dict[str, Any]) -> Any:
    def edit(docs: Docs) -> None:
        docs["threshold_sets.json"][0]["document"] = document

    return edit


def _full(**changes: Any) -> dict[str, Any]:
    document = ThresholdSet.default("ewalk").to_dict()
    detector = changes.pop("detector", {})
    thresholds = changes.pop("thresholds", {})
    document["detector"] |= detector
    document["thresholds"] |= thresholds
    return document | changes


#: Documents a proposal may or may not be refused for; the import must decide the same.
DOCUMENTS = {
    "W-S outside Ω": _full(thresholds={"W-S": 9999.0}),
    "tiny THR band, endless refractory": _full(
        thr_band_deg=[0.0, 1e-9], detector={"mhf_refractory_s": 1e300}
    ),
    "MHF age outside its envelope": _full(detector={"icf2_max_mhf_age_s": 99.0}),
    "unknown detector setting": _full(detector={"turbo": 1.0}),
    "another exoskeleton": ThresholdSet.default("autonomyo").to_dict(),
    "a threshold as text": _full(thresholds={"S-W": "-4"}),
    "in bounds": _full(thresholds={"W-SA": 49.0}),
}


@pytest.mark.parametrize("name", DOCUMENTS)
def test_documents_are_checked_as_a_proposal_is(
    source: Path, settings: Settings, tmp_path: Path, name: str
) -> None:
    """Import refuses a document exactly when a proposal through the API would be refused."""
    document = DOCUMENTS[name]
    engine = make_engine(settings)
    upgrade(engine)
    with transaction(session_factory(engine)) as s:
        probe = create_subject(
            s, subject_in=SubjectCreate(code="PROBE", exo_model="ewalk"), actor="t"
        )
        try:
            parse_document(s, subject=probe, document=document)
            proposal_refusal = None
        except InvalidInputError as exc:
            proposal_refusal = exc.message
    engine.dispose()
    _target(settings)
    code, _, stderr = _import(settings, forge(source, tmp_path / "d.zip", _with_document(document)))
    if proposal_refusal is None:
        assert code == 0, stderr
        assert _sets(settings)[0].document == ThresholdSet.from_dict(document).to_dict()
    else:
        assert code == 2, stderr
        assert "threshold set version 1" in stderr
        expected = proposal_refusal.replace("PROBE", CODE).rstrip(".")
        assert expected in stderr, (expected, stderr)
        assert stderr.count("\n") == 1
        engine = make_engine(settings)
        with transaction(session_factory(engine)) as s:
            assert s.scalar(select(func.count()).select_from(ThresholdSetRow)) == 0
            assert s.scalar(select(func.count()).where(SubjectRow.code == CODE)) == 0
        engine.dispose()


def test_a_partial_document_is_refused(source: Path, settings: Settings, tmp_path: Path) -> None:
    """An API proposal may send only {thresholds: …} over the approved set; a zip may not."""
    _target(settings)
    forged = forge(source, tmp_path / "p.zip", _with_document({"thresholds": {"W-S": 20.0}}))
    assert "a full threshold document" in _refused(settings, forged)


BAD_CODES = [
    "../../../escaped",
    '=HYPERLINK("http://x.example","open")',
    "A\r\nB",
    "S01\n",
    "",
    "x" * 65,
]


@pytest.mark.parametrize("bad", BAD_CODES)
def test_a_bad_subject_code_is_refused(
    source: Path, settings: Settings, tmp_path: Path, bad: str
) -> None:
    def edit(docs: Docs) -> None:
        docs["subject.json"]["code"] = bad

    _target(settings)
    stderr = _refused(settings, forge(source, tmp_path / "c.zip", edit))
    assert "subject.json, code:" in stderr
    assert "letters, digits" in stderr  # the API's own hint


@pytest.mark.parametrize("bad", ["../EXO-T1", "EXO\nT1", "=cmd|' /C calc'!A0"])
def test_a_bad_device_serial_is_refused(
    source: Path, settings: Settings, tmp_path: Path, bad: str
) -> None:
    def edit(docs: Docs) -> None:
        docs["sessions.json"][0]["device_serial"] = bad

    _target(settings)
    assert "sessions.json, [0].device_serial:" in _refused(
        settings, forge(source, tmp_path / "s.zip", edit)
    )


def _set(name: str, value: Any) -> Any:
    def edit(docs: Docs) -> None:
        docs["threshold_sets.json"][0][name] = value

    return edit


def _trial(name: str, value: Any) -> Any:
    def edit(docs: Docs) -> None:
        docs["sessions.json"][0]["trials"][0][name] = value

    return edit


def _label(name: str, value: Any) -> Any:
    def edit(docs: Docs) -> None:
        docs["labels.json"][0][name] = value

    return edit


def _subject(name: str, value: Any) -> Any:
    def edit(docs: Docs) -> None:
        docs["subject.json"][name] = value

    return edit


def _duplicate_version(docs: Docs) -> None:
    docs["threshold_sets.json"][1]["version"] = docs["threshold_sets.json"][0]["version"]


def _duplicate_label(docs: Docs) -> None:
    """Caught by the database's unique constraint, the checks' backstop."""
    docs["labels.json"][1]["client_id"] = docs["labels.json"][0]["client_id"]


def _unknown_trial(docs: Docs) -> None:
    docs["labels.json"][0]["trial"] = 9


def _bad_job(docs: Docs) -> None:
    docs["threshold_sets.json"][0]["tuning_job"] = {"n": 4}


#: A field of the zip broken → the start of the location its error line names.
BAD_FIELDS = {
    "set status": (_set("status", "bogus"), "threshold_sets.json, [0].status:"),
    "set version as text": (_set("version", "1"), "threshold_sets.json, [0].version:"),
    "set version 0": (_set("version", 0), "threshold_sets.json, [0].version:"),
    "duplicate version": (_duplicate_version, "threshold set version 1 appears twice"),
    "set method": (_set("source_method", "oracle"), "threshold_sets.json, [0].source_method:"),
    "set's unknown job": (_bad_job, "names tuning job 4"),
    "trial status": (_trial("status", "bogus"), "sessions.json, [0].trials[0].status:"),
    "trial metadata with a line break": (
        _trial("file_metadata", {"leg": "left\r\nsubject: X"}),
        "sessions.json, [0].trials[0].file_metadata:",
    ),
    "label mode": (_label("mode", "fly"), "labels.json, [0].mode:"),
    "label time": (_label("t_s", "soon"), "labels.json, [0].t_s:"),
    "label of no trial": (_unknown_trial, "names trial '1-9', which is not in sessions.json"),
    "creator not an email": (_label("created_by", "a\nb"), "labels.json, [0].created_by:"),
    "time without a zone": (
        _label("created_at", "2026-01-01T00:00:00"),
        "labels.json, [0].created_at:",
    ),
    "latency as a bool": (
        _label("latency_correction_s", True),
        "labels.json, [0].latency_correction_s:",
    ),
    "subject height 1e9": (_subject("height_cm", 1e9), "subject.json, height_cm:"),
    "label client id twice": (_duplicate_label, "The export breaks a rule of this database"),
}


@pytest.mark.parametrize("name", BAD_FIELDS)
def test_a_bad_field_is_one_error_line(
    source: Path, settings: Settings, tmp_path: Path, name: str
) -> None:
    edit, where = BAD_FIELDS[name]
    _target(settings)
    stderr = _refused(settings, forge(source, tmp_path / "b.zip", edit))
    assert where in stderr, stderr


def test_an_open_session_arrives_ended(source: Path, settings: Settings) -> None:
    """The source's session was open on a device this database knows: an import binds no
    device (it would give the device the imported subject), so it arrives ended."""
    _target(settings)
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        create_device(s, device_in=DeviceCreate(serial="EXO-B1", exo_model="ewalk"), actor="t")
    engine.dispose()
    code, _, stderr = _import(settings, source)
    assert code == 0, stderr
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        (visit,) = s.scalars(
            select(VisitSessionRow).join(SubjectRow).where(SubjectRow.code == CODE)
        )
        assert visit.device_id is not None  # which device recorded it is kept
        assert visit.ended_at is not None
        assert s.scalar(select(func.count()).where(TrialRow.status == "recording")) == 0
        (entry,) = list_events(s, action="subject.imported")
        assert entry.after is not None
        assert entry.after["sessions_ended"] == [1]
    engine.dispose()


def test_the_zip_trial_file_has_no_live_formula(source: Path) -> None:
    """The trial CSV in the zip keeps free-text metadata, its cells neutralised (OWASP)."""
    text = read_zip(source)["trials/1-1.csv"].decode()
    (note,) = [line for line in text.splitlines() if line.startswith("# note:")]
    assert note == "# note: " + FORMULA_NOTE.replace(",=", ",'=")


def _signature(settings: Settings) -> dict[str, Any]:
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        (entry,) = list_events(s, action="subject.imported")
        assert entry.after is not None
        found: dict[str, Any] = entry.after["signature"]
    engine.dispose()
    return found


def test_a_signed_zip_verifies_with_the_exporters_key(source: Path, settings: Settings) -> None:
    """``--trusted-key`` (the exporting server's public key) verifies manifest.sig."""
    _target(settings)
    trusted = source.parent / "source-key.pem"
    code, stdout, stderr = cli(settings, "import", source, "--as", HERE, "--trusted-key", trusted)
    assert code == 0, stderr
    assert "signature verified" in stdout
    signature = _signature(settings)
    assert signature["signed"]
    assert signature["verified"]
    assert [r.status for r in _sets(settings)] == ["proposed", "proposed"]  # still proposals


def test_without_a_trusted_key_the_signature_is_not_taken_on_trust(
    source: Path, settings: Settings
) -> None:
    _target(settings)
    code, stdout, stderr = _import(settings, source)
    assert code == 0, stderr
    assert "not verified (give --trusted-key" in stdout
    pinned = load_public_key((source.parent / "source-key.pem").read_bytes())
    assert _signature(settings) == {"signed": True, "key_id": key_id(pinned), "verified": False}


def _other_key(tmp_path: Path) -> SigningKey:
    return load_or_create(tmp_path / "other" / "key.pem")


def test_a_trusted_key_refuses_every_other_zip(
    source: Path, settings: Settings, tmp_path: Path
) -> None:
    """Changed after signing, signed with another key, not signed: refused, nothing written."""
    _target(settings)
    trusted = source.parent / "source-key.pem"

    def refused(path: Path) -> str:
        code, _, stderr = cli(settings, "import", path, "--as", HERE, "--trusted-key", trusted)
        assert code == 2, stderr
        assert stderr.count("\n") == 1
        _nothing_written(settings)
        return stderr

    forged = forge(source, tmp_path / "f.zip", _set("status", "approved"))
    assert "does not verify with the trusted key" in refused(forged)
    other = _other_key(tmp_path)
    manifest = read_zip(source)["manifest.json"]
    resigned = replaced(source, tmp_path / "o.zip", "manifest.sig", sign_manifest(manifest, other))
    assert f"signed with key {other.key_id}, not with the trusted key" in refused(resigned)
    unsigned = replaced(source, tmp_path / "u.zip", "manifest.sig", None)
    assert "The zip is not signed" in refused(unsigned)
    # The other key verifies its own signature: the check is the key, not the file.
    (tmp_path / "other.pem").write_text(other.public_info()["pem"])
    code, _, stderr = cli(
        settings, "import", resigned, "--as", HERE, "--trusted-key", tmp_path / "other.pem"
    )
    assert code == 0, stderr


def test_a_verdict_in_the_zip_is_the_exporters_word(
    source: Path, settings: Settings, tmp_path: Path
) -> None:
    """A zip claiming its sets were judged and offered here: they are judged here anyway."""

    def claim_offered(docs: Docs) -> None:
        for doc in docs["threshold_sets.json"]:
            doc["metrics"] = doc["metrics"] | {
                "offered": True,
                "approve_despite": [],
                "regressions": [],
                "judged": {"at": "proposal", "against": {"table_i": "ewalk"}},
            }

    _target(settings)
    code, _, stderr = _import(settings, forge(source, tmp_path / "o.zip", claim_offered))
    assert code == 0, stderr
    sets = _sets(settings)
    assert all("judged" not in r.metrics for r in sets)  # the claim of a judgement is dropped
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        here = get_by_email(s, HERE)
        assert here is not None
        with pytest.raises(NotAcknowledgedError):  # judged here: not offered on this trial
            approve(
                s,
                set_id=sets[1].id,
                user=here,
                password=PASSWORD,
                meaning="reviewed",
                if_match=2,
                allow_self_approval=True,
            )
    engine.dispose()


def test_concurrent_imports_of_one_zip_make_one_subject(source: Path, settings: Settings) -> None:
    """Eight imports of one zip at once (two operators, a retried script): exactly one makes
    the subject; the others are refused in a sentence and write nothing of their own."""
    _target(settings)
    engine = make_engine(settings)
    factory = session_factory(engine)
    data = source.read_bytes()
    start = threading.Barrier(SENDS)
    outcomes: list[str] = []

    def one() -> None:
        start.wait()
        try:
            with transaction(factory) as s:
                import_subject(s, data=data, as_user=get_by_email(s, HERE))
            outcomes.append("imported")
        except (ConflictError, InvalidInputError) as exc:
            outcomes.append(exc.message)

    threads = [threading.Thread(target=one) for _ in range(SENDS)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=300)
    assert len(outcomes) == SENDS, outcomes
    assert outcomes.count("imported") == 1, outcomes
    refusal = (
        f"A subject with the code {CODE!r} exists already; an import never merges into an "
        "existing subject."
    )
    assert [o for o in outcomes if o != "imported"] == [refusal] * (SENDS - 1)
    with transaction(factory) as s:
        assert s.scalar(select(func.count()).select_from(SubjectRow)) == 1
        assert len(list_events(s, action="subject.imported")) == 1
        assert [r.version for r in _sets(settings)] == [1, 2]
        assert verify_chain(s).ok
    engine.dispose()
