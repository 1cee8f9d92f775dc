"""The threshold sets of a subject zip become proposals of this database (``exotune import``).

An approval is a signature of a user of this database (their password, a meaning, the
audit entry written with it); no zip can carry one, and the manifest's SHA-256s do not say
who wrote the zip. So every imported set is stored **proposed**, whatever status the zip
gives it, and its document is checked as ``POST /subjects/{id}/threshold-sets`` checks a
proposal (``parse_document``: a full document for the subject's exoskeleton, every
threshold in Ω, the band and the detector settings within the bounds of
``ThresholdSet.from_dict``), then as an approval checks it (``ThresholdSet.validate``).
The imported subject therefore has no approved set, and a device on it gets no
thresholds of it, until a clinician here approves one (``POST /threshold-sets/{id}/approve``
with their password, as for any proposal); at most one approved set per subject holds
since nothing imported is approved.

What the source said of a set (its status, who proposed and decided it, when, with which
meaning) is kept in ``metrics.imported`` as information, with the manifest's hash; the
rest of its metrics (the tuning job's figures and verdict) are kept as they were, as the
exporting server's word: approving an imported set judges it here first, on this database's
trials (``set_verdicts``), and that verdict decides what the approval must confirm. The
set's ``created_by`` is the importing user (None without ``--as``), and each set gets a
``threshold_set.imported`` audit entry by the importer.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from ...core.types import ThresholdSet
from ..db.models import SubjectRow, ThresholdSetRow, UserRow
from ..errors import InvalidInputError
from . import audit
from .archive import iso
from .archive_documents import SetDoc
from .threshold_sets import parse_document, snapshot

IMPORTED_NOTE = (
    "What the exporting database said of this set; information only. The set was imported "
    "as proposed: only an approval in this database lets a device use it."
)


def _proposal(session: Session, subject: SubjectRow, doc: SetDoc) -> ThresholdSet:
    """The set's thresholds, checked as ``POST /subjects/{id}/threshold-sets`` checks them."""
    where = f"threshold_sets.json, threshold set version {doc.version}"
    if "exo_model" not in doc.document:
        raise InvalidInputError(
            f"{where}: needs a full threshold document (with exo_model, as exported); "
            "a change of some thresholds only is for proposals through the API."
        )
    try:
        return parse_document(session, subject=subject, document=doc.document).validate()
    except InvalidInputError as exc:
        raise InvalidInputError(f"{where}: {exc.message}") from None
    except ValueError as exc:  # validate(): the same bounds, said by the core
        raise InvalidInputError(f"{where}: {exc}.") from None


def _origin(doc: SetDoc, manifest_sha256: str) -> dict[str, Any]:
    """What the source said of a set: kept as information, never as a decision here."""
    return {
        "status": doc.status,
        "version": doc.version,
        "created_by": doc.created_by,
        "created_at": iso(doc.created_at),
        "decided_by": doc.decided_by,
        "decided_at": iso(doc.decided_at),
        "decision_meaning": doc.decision_meaning,
        "manifest_sha256": manifest_sha256,
        "note": IMPORTED_NOTE,
    }


def import_sets(
    session: Session,
    *,
    subject: SubjectRow,
    docs: list[SetDoc],
    job_ids: dict[int, int],
    importer: UserRow | None,
    manifest_sha256: str,
) -> list[int]:
    """Every set as a proposal of this database (versions kept); returns the versions."""
    actor = audit.actor_of(user=importer)
    for doc in sorted(docs, key=lambda d: d.version):
        thresholds = _proposal(session, subject, doc)
        job = doc.tuning_job
        if job is not None and job.n not in job_ids:
            raise InvalidInputError(
                f"threshold_sets.json, threshold set version {doc.version} names tuning job "
                f"{job.n}, which is not in tuning_jobs.json."
            )
        row = ThresholdSetRow(
            subject_id=subject.id,
            version=doc.version,
            status="proposed",
            document=thresholds.to_dict(),
            source_method=doc.source_method,
            tuning_job_id=None if job is None else job_ids[job.n],
            # "judged" would say this server judged it (set_verdicts): it is judged here anew.
            metrics={k: v for k, v in doc.metrics.items() if k != "judged"}
            | {"imported": _origin(doc, manifest_sha256)},
            created_by=importer.id if importer is not None else None,
        )
        session.add(row)
        session.flush()
        audit.record(
            session,
            actor=actor,
            action="threshold_set.imported",
            entity_type="threshold_set",
            entity_id=row.id,
            after=snapshot(row) | {"source_status": doc.status},
        )
    return sorted(d.version for d in docs)
