"""Subject zips for the import tests: a small real one, and forgeries of it.

``forge`` edits the JSON documents of a zip written by ``exotune export`` and writes a new
manifest with the SHA-256 of every changed file, as anyone can: the manifest's hashes are
checksums, not a signature, so a forged zip passes them (issue 17, finding 3).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from exotune.core.trialio import format_trial
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.schemas.devices import DeviceCreate
from exotune.server.schemas.subjects import SubjectCreate
from exotune.server.schemas.trials import SessionCreate
from exotune.server.services.approvals import approve
from exotune.server.services.devices import create_device
from exotune.server.services.sessions import create_session
from exotune.server.services.subjects import create_subject
from exotune.server.services.threshold_sets import propose_manual
from exotune.server.services.trial_import import import_trial
from exotune.server.services.users import create_user
from exotune.server.settings import Settings
from recordings_synth import sim_trials

DOCUMENTS = ("subject.json", "sessions.json", "labels.json", "threshold_sets.json",
             "tuning_jobs.json", "audit.json")  # fmt: skip
CODE = "BND-001"
CLINICIAN = "clinician@source.example"
PASSWORD = "correct horse battery"
#: A free-text metadata line of the source's trial file, with a formula after a comma.
FORMULA_NOTE = 'left knee brace,=HYPERLINK("http://x.example/?"&A1,"help")'

Docs = dict[str, Any]


def build_source(settings: Settings) -> None:
    """One subject on a device: a labelled trial, version 1 approved, version 2 proposed."""
    engine = make_engine(settings)
    upgrade(engine)
    with transaction(session_factory(engine)) as s:
        clinician = create_user(s, email=CLINICIAN, role="clinician", password=PASSWORD, actor="t")
        device, _ = create_device(
            s, device_in=DeviceCreate(serial="EXO-B1", exo_model="ewalk"), actor="t"
        )
        subject = create_subject(
            s, subject_in=SubjectCreate(code=CODE, exo_model="ewalk"), actor="t"
        )
        visit = create_session(
            s,
            session_in=SessionCreate(subject_id=subject.id, device_id=device.id),
            user_id=clinician.id,
            actor=CLINICIAN,
        )
        trial = sim_trials(1)[0]
        text = format_trial(trial).replace("# subject: SIM-001", f"# subject: {CODE}")
        text = f"# note: {FORMULA_NOTE}\n" + text
        import_trial(
            s,
            session_id=visit.id,
            data=text.encode(),
            filename="t1.csv",
            user_id=clinician.id,
            actor=CLINICIAN,
        )
        first = propose_manual(
            s, subject_id=subject.id, document={"thresholds": {"W-S": 20.0}}, user=clinician
        )
        approve(
            s,
            set_id=first.id,
            user=clinician,
            password=PASSWORD,
            meaning="reviewed",
            if_match=1,
            allow_self_approval=True,
            approve_despite=first.metrics["approve_despite"],  # judged on the one trial
        )
        propose_manual(
            s, subject_id=subject.id, document={"thresholds": {"W-S": 21.0}}, user=clinician
        )
    engine.dispose()


def read_zip(path: Path) -> dict[str, bytes]:
    """Every file of a zip by name."""
    with zipfile.ZipFile(path) as archive:
        return {info.filename: archive.read(info) for info in archive.infolist()}


def forge(path: Path, out: Path, edit: Callable[[Docs], None]) -> Path:
    """A copy of the zip at ``path`` whose documents ``edit`` changed, with a matching
    manifest; its ``manifest.sig`` is kept as it was (so it no longer matches)."""
    files = read_zip(path)
    docs = {name: json.loads(files[name]) for name in DOCUMENTS}
    edit(docs)
    files |= {name: json.dumps(doc, indent=1).encode() for name, doc in docs.items()}
    manifest = json.loads(files.pop("manifest.json"))
    old_signature = files.pop("manifest.sig", None)
    manifest["sha256"] = {name: hashlib.sha256(data).hexdigest() for name, data in files.items()}
    with zipfile.ZipFile(out, "w") as archive:
        archive.writestr("manifest.json", json.dumps(manifest))
        if old_signature is not None:
            archive.writestr("manifest.sig", old_signature)
        for name, data in files.items():
            archive.writestr(name, data)
    return out


def replaced(path: Path, out: Path, name: str, data: bytes | None) -> Path:
    """A copy of the zip at ``path`` with the file ``name`` replaced by ``data`` (None: dropped)."""
    files: dict[str, bytes | None] = {**read_zip(path), name: data}
    with zipfile.ZipFile(out, "w") as archive:
        for other, content in files.items():
            if content is not None:
                archive.writestr(other, content)
    return out
