"""Import a recorded trial file: samples become chunks, its ground-truth modes become labels."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from sqlalchemy.orm import Session

from ...core.trial import Trial as CoreTrial
from ...core.trialio import TrialFormatError, parse_trial
from ...core.types import UNLABELLED, Mode
from ..db.base import utcnow
from ..db.models import Label, LabelEdit, SampleChunk, Subject, Trial
from ..errors import InvalidInputError
from . import audit
from .chunks import decode_chunk, encode_chunk, stored_columns
from .labels import snapshot as label_snapshot
from .sessions import new_trial, open_session

CHUNK_SAMPLES = 1000
MAX_FILENAME_CHARS = 255


def _parse(data: bytes, filename: str) -> CoreTrial:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(
            f"The trial file {filename} is not UTF-8 text (byte {exc.start}); save it as UTF-8."
        ) from None
    try:
        return parse_trial(text, name=filename)
    except TrialFormatError as exc:
        detail = str(exc)
        raise InvalidInputError(
            f"The trial file is not valid: {detail}" + ("" if detail.endswith(".") else ".")
        ) from None


def _chunks(trial_id: int, parsed: CoreTrial) -> list[SampleChunk]:
    rate = parsed.sample_rate_hz
    rows = []
    for seq, start in enumerate(range(0, len(parsed), CHUNK_SAMPLES)):
        part = slice(start, start + CHUNK_SAMPLES)
        t0_s = float(parsed.time_s[start])
        nominal = t0_s + np.arange(len(parsed.time_s[part])) / rate
        columns: dict[str, npt.NDArray[np.generic]] = {
            "thigh_angle_deg": parsed.thigh_angle_deg[part],
            "grf": parsed.grf[part],
            "time_offset_s": parsed.time_s[part] - nominal,
        }
        if parsed.thigh_velocity_deg_s is not None:
            columns["thigh_velocity_deg_s"] = parsed.thigh_velocity_deg_s[part]
        if parsed.fsm_mode is not None:
            columns["fsm_mode"] = parsed.fsm_mode[part]
        with np.errstate(over="ignore"):  # a value beyond float32 becomes inf: refused next
            arrays = {name: values.astype(np.float32) for name, values in columns.items()}
        for name, values in arrays.items():
            bad = np.flatnonzero(~np.isfinite(values))
            if len(bad):
                what = "time, off the regular t0 + i / rate," if name == "time_offset_s" else name
                raise InvalidInputError(
                    f"The trial file's sample {start + int(bad[0]) + 1} has a {what} beyond "
                    "the float32 range (±3.4e38) samples are stored in."
                )
        payload, digest = encode_chunk(arrays, t0_s=t0_s, sample_rate_hz=rate)
        rows.append(
            SampleChunk(
                trial_id=trial_id,
                seq=seq,
                t0_s=t0_s,
                sample_rate_hz=rate,
                n_samples=len(arrays["grf"]),
                columns=stored_columns(arrays),
                payload=payload,
                content_hash=digest,
            )
        )
    return rows


def _gt_labels(trial_id: int, parsed: CoreTrial, time_s: np.ndarray, user_id: int) -> list[Label]:
    """One label per change of the labelled mode, at the (stored) time of the change."""
    if parsed.mode is None:
        return []
    labels: list[Label] = []
    previous = UNLABELLED
    for index in np.flatnonzero(parsed.mode != UNLABELLED):
        code = int(parsed.mode[index])
        if code == previous:
            continue
        previous, t_s = code, float(time_s[index])
        labels.append(
            Label(
                trial_id=trial_id,
                client_id=f"import-{len(labels)}",
                mode=Mode.from_code(code).value,
                pressed_t_s=t_s,
                latency_correction_s=0.0,
                t_s=t_s,
                created_by=user_id,
            )
        )
    return labels


def import_trial(
    session: Session, *, session_id: int, data: bytes, filename: str, user_id: int, actor: str
) -> Trial:
    """Store a trial file of the session's subject as an ``imported`` trial with its GT labels.

    The session must not have ended (409).
    """
    visit = open_session(session, session_id=session_id)
    if len(filename) > MAX_FILENAME_CHARS:  # the trial's name column
        raise InvalidInputError(
            f"The file name has {len(filename)} characters; at most {MAX_FILENAME_CHARS}."
        )
    parsed = _parse(data, filename)
    code = session.get_one(Subject, visit.subject_id).code
    if parsed.subject and parsed.subject != code:
        raise InvalidInputError(
            f"The file is of subject {parsed.subject!r} but session {visit.id} is of subject "
            f"{code!r}; import it into a session of that subject."
        )
    now = utcnow()
    trial = new_trial(
        session,
        visit=visit,
        status="imported",
        name=filename,
        sample_rate_hz=parsed.sample_rate_hz,
        file_metadata=dict(parsed.metadata),
        started_at=now,
        stopped_at=now,
    )
    chunks = _chunks(trial.id, parsed)
    stored_time_s = np.concatenate([decode_chunk(row)["time_s"] for row in chunks])
    labels = _gt_labels(trial.id, parsed, stored_time_s, user_id)
    session.add_all([*chunks, *labels])
    session.flush()  # the labels get their ids; their history starts with the import
    session.add_all(
        LabelEdit(label_id=label.id, actor_id=user_id, before=None, after=label_snapshot(label))
        for label in labels
    )
    trial.label_revision = 1 if labels else 0
    audit.record(
        session,
        actor=actor,
        action="trial.imported",
        entity_type="trial",
        entity_id=trial.id,
        after={
            "session_id": visit.id,
            "number": trial.number,
            "file": filename,
            "samples": len(parsed),
            "labels": len(labels),
        },
    )
    return trial
