"""Import recorded trial files: samples become chunks, their ground-truth modes labels.

One exotune trial CSV (:func:`import_trial`), or several files at once
(:func:`import_files`): exotune CSV, exotune Parquet, or other tools' CSV/TSV read
with a column mapping (``exotune.core.recordings``, docs/import.md). Parsing and
storing are apart (:func:`parse_files`, :func:`store_trial`) so that a dry run
reports what would be stored, and a real import stores all files or none.
"""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime

import numpy as np
import numpy.typing as npt
from sqlalchemy.orm import Session

from ...core.recordings import (
    MAPPING_LEGS,
    UNKNOWN_LEG,
    ColumnMapping,
    FileResult,
    ImportReport,
    MappingError,
    Problem,
    decode,
    label_count,
    load_mapping,
    load_preset,
    parse_mapping_text,
    preset_names,
    read_recording,
)
from ...core.trial import Trial
from ...core.trialio import TrialFormatError, parse_trial
from ...core.types import EXO_MODELS, UNLABELLED, Mode
from ..db.base import utcnow
from ..db.models import (
    LabelEditRow,
    LabelRow,
    SubjectRow,
    TrialRow,
    VisitSessionRow,
)
from ..errors import InvalidInputError
from ..schemas.common import CODE_HINT
from . import audit
from .chunk_store import NewChunk, insert_chunks
from .chunks import decode_chunk
from .codes import is_code, shown
from .labels import snapshot as label_snapshot
from .sessions import new_trial, open_session

CHUNK_SAMPLES = 1000
#: Time steps closer than this on average are a jittery clock, not chunk boundaries
#: (a device sends 0.1 s chunks: 10 samples at 100 Hz, 50 at 500 Hz).
MIN_SAMPLES_BETWEEN_STEPS = 8
#: Longest file name read (a name_pattern is matched against it; names are never stored).
MAX_FILENAME_CHARS = 255
#: Files in one import request or command.
MAX_FILES = 200
#: Samples of all files of one import request or command together (after resampling):
#: about 40 bytes each while parsed, so at most ~200 MB (docs/import.md, docs/api.md).
MAX_IMPORT_SAMPLES = 5_000_000
#: Problems named in the sentence of a refused import (all are in a dry run's report).
PROBLEMS_IN_DETAIL = 3
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _parse(data: bytes, filename: str) -> Trial:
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


def _chunk_bounds(time_s: npt.NDArray[np.float64], rate: float) -> list[tuple[int, int]]:
    """(start, stop) of the stored chunks: at most CHUNK_SAMPLES each, and a new chunk at
    each step of the time stamps when they step only now and then.

    A live trial's times step at its device chunks' boundaries (each t0 is the device clock
    at the chunk's first sample); starting a chunk there keeps every sample on its chunk's
    grid t0 + i / rate (offset 0), so an exported live trial imports back bit for bit.
    Times that wander at every sample (a jittery clock) are not split: the float32
    offsets carry them.
    """
    n = len(time_s)
    dt = np.diff(time_s)
    resolution = 16 * float(np.spacing(np.max(np.abs(time_s)))) if n else 0.0
    steps = np.flatnonzero(np.abs(dt - 1.0 / rate) > max(resolution, 1e-6 / rate)) + 1
    if len(steps) * MIN_SAMPLES_BETWEEN_STEPS > n:
        steps = steps[:0]
    edges = [0, *steps.tolist(), n]
    return [
        (start, min(start + CHUNK_SAMPLES, stop))
        for begin, stop in itertools.pairwise(edges)
        for start in range(begin, stop, CHUNK_SAMPLES)
    ]


def _chunks(trial_id: int, parsed: Trial, received_at: datetime) -> list[NewChunk]:
    rate = parsed.sample_rate_hz
    rows = []
    for seq, (start, stop) in enumerate(_chunk_bounds(parsed.time_s, rate)):
        part = slice(start, stop)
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
        rows.append(
            NewChunk.encode(
                arrays,
                trial_id=trial_id,
                seq=seq,
                t0_s=t0_s,
                sample_rate_hz=rate,
                received_at=received_at,
            )
        )
    return rows


def _gt_labels(trial_id: int, parsed: Trial, time_s: np.ndarray, user_id: int) -> list[LabelRow]:
    """One label per change of the labelled mode, at the (stored) time of the change."""
    if parsed.mode is None:
        return []
    labels: list[LabelRow] = []
    previous = UNLABELLED
    for index in np.flatnonzero(parsed.mode != UNLABELLED):
        code = int(parsed.mode[index])
        if code == previous:
            continue
        previous, t_s = code, float(time_s[index])
        labels.append(
            LabelRow(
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


def file_digest(data: bytes) -> str:
    """The SHA-256 of an uploaded file's bytes, in hex: what links a stored trial to its file."""
    return hashlib.sha256(data).hexdigest()


def import_trial(
    session: Session, *, session_id: int, data: bytes, filename: str, user_id: int, actor: str
) -> TrialRow:
    """Store a trial file of the session's subject as an ``imported`` trial with its GT labels.

    The session must not have ended (409).
    """
    visit = open_session(session, session_id=session_id)
    if len(filename) > MAX_FILENAME_CHARS:
        raise InvalidInputError(
            f"The file name has {len(filename)} characters; at most {MAX_FILENAME_CHARS}."
        )
    parsed = _parse(data, filename)
    code = session.get_one(SubjectRow, visit.subject_id).code
    if parsed.subject and not is_code(parsed.subject):
        raise InvalidInputError(f"The file cannot be imported: {not_a_code(parsed.subject)}.")
    if parsed.subject and parsed.subject != code:
        raise InvalidInputError(_other_subject(parsed.subject, visit.id, code))
    return store_trial(
        session,
        visit=visit,
        parsed=parsed,
        file_sha256=file_digest(data),
        file_bytes=len(data),
        user_id=user_id,
        actor=actor,
    )


def not_a_code(found: str) -> str:
    """The problem of a file whose subject line is no code the API would accept."""
    return f"the file's subject {shown(found)} is not a subject code ({CODE_HINT})"


def _other_subject(found: str, session_id: int, code: str) -> str:
    return (
        f"The file is of subject {found!r} but session {session_id} is of subject "
        f"{code!r}; import it into a session of that subject."
    )


def store_trial(
    session: Session,
    *,
    visit: VisitSessionRow,
    parsed: Trial,
    file_sha256: str,
    file_bytes: int,
    user_id: int,
    actor: str,
) -> TrialRow:
    """Store a parsed trial in an open session as an ``imported`` trial with its GT labels.

    The file's name is not kept (it may hold a person's name: ``Mueller_Hans_walk1.csv``):
    the trial is "trial N" of its session, and its audit entry holds the SHA-256
    (``file_digest``) and size of the uploaded bytes, which trace it to its file
    (``sha256sum``).
    """
    now = utcnow()
    trial = new_trial(
        session,
        visit=visit,
        status="imported",
        name=None,
        sample_rate_hz=parsed.sample_rate_hz,
        file_metadata=dict(parsed.metadata),
        started_at=now,
        stopped_at=now,
    )
    chunks = _chunks(trial.id, parsed, now)
    stored_time_s = np.concatenate([decode_chunk(row)["time_s"] for row in chunks])
    labels = _gt_labels(trial.id, parsed, stored_time_s, user_id)
    insert_chunks(session.connection(), chunks)  # the trial is flushed (it has its id)
    session.add_all(labels)
    session.flush()  # the labels get their ids; their history starts with the import
    session.add_all(
        LabelEditRow(label_id=label.id, actor_id=user_id, before=None, after=label_snapshot(label))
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
            "file_sha256": file_sha256,
            "file_bytes": file_bytes,
            "samples": len(parsed),
            "labels": len(labels),
        },
    )
    return trial


@dataclass(frozen=True, slots=True)
class UploadedFile:
    """One file of a multi-file import: its name (or relative path) and bytes.

    ``path``, when given, is what a mapping's ``name_pattern`` sees instead of ``name``
    (the CLI gives the imported folder's path too); it is never shown or stored.
    """

    name: str
    data: bytes
    path: str | None = None


@dataclass(frozen=True, eq=False)
class ImportOutcome:
    """What an import found per file, and the trials it stored (none in a dry run)."""

    report: ImportReport
    trials: list[TrialRow]
    dry_run: bool
    digests: list[str]  # per file, in the report's order

    @property
    def trial_ids(self) -> list[int | None]:
        """Per file, the trial it became (None in a dry run)."""
        if self.dry_run:
            return [None] * len(self.digests)
        return [trial.id for trial in self.trials]


def resolve_mapping(
    *, mapping_text: str | None, preset: str | None, allow_name_pattern: bool = False
) -> ColumnMapping | None:
    """The mapping of an import: text (TOML/JSON), a preset, or text extending the preset.

    None means the files are exotune trial files. A mistake is a 422 naming the key.
    ``allow_name_pattern``: the text may hold a ``name_pattern`` (a mapping file of the
    CLI, whose user runs it on their own files); never for text sent over the API.
    """
    try:
        if mapping_text is None:
            if preset is None:
                return None
            if preset not in preset_names():
                raise MappingError(
                    "preset", f"no preset {preset!r}; presets: {', '.join(preset_names())}"
                )
            return load_preset(preset)
        data = parse_mapping_text(mapping_text)
        if "name_pattern" in data and not allow_name_pattern:
            # Python's re has no time limit: a pattern sent over HTTP could hold a worker
            # for minutes (catastrophic backtracking). Presets and CLI mapping files keep it.
            raise MappingError(
                "name_pattern",
                "is not accepted over the API (a regular expression from a client could run "
                "for minutes); the session names the subject, or use exotune import-trials",
            )
        if preset is not None:
            if data.get("extends", preset) != preset:
                raise MappingError(
                    "extends", f"is {data['extends']!r} but the preset {preset!r} was chosen too"
                )
            data = {"extends": preset, "name": f"{preset} (corrected)"} | data
        return load_mapping(data)
    except MappingError as exc:
        raise InvalidInputError(f"The mapping is not valid: {exc}.") from None


def parse_file(
    upload: UploadedFile,
    *,
    mapping: ColumnMapping | None,
    leg: str | None,
    subject: str,
    exo_model: str | None = None,
    body_mass_kg: float | None = None,
    subject_known: bool = True,
) -> FileResult:
    """Read one file (exotune CSV, exotune Parquet, or with ``mapping``) and check it fits.

    ``exo_model`` is the subject's: a file of another exoskeleton is a problem.
    ``body_mass_kg`` is the subject's, for a GRF in % body weight; ``subject_known`` False:
    a dry run for a subject not created yet (what needs it is not checked).
    """
    name = upload.name
    if len(name) > MAX_FILENAME_CHARS:  # before any matching
        message = f"the file name has {len(name)} characters; at most {MAX_FILENAME_CHARS}"
        return FileResult(name[:60] + "…", None, (Problem(name[:60] + "…", None, None, message),))
    if name.lower().endswith(".parquet"):
        result = _exotune_file(name, lambda: _read_parquet(upload.data, name))
    elif mapping is None:
        result = _exotune_file(name, lambda: _parse_exotune_csv(upload.data, name))
    else:
        try:
            result = read_recording(
                upload.data,
                name=name,
                mapping=mapping,
                leg=leg,
                subject=subject,
                exo_model=exo_model,
                path=upload.path,
                body_mass_kg=body_mass_kg,
                subject_known=subject_known,
            )
        except MappingError as exc:
            raise InvalidInputError(f"The mapping does not fit this import: {exc}.") from None
    problems = list(result.problems)
    trial = result.trial
    if trial is not None:
        if trial.subject and not is_code(trial.subject):
            problems.append(Problem(name, None, None, not_a_code(trial.subject)))
        elif trial.subject and trial.subject != subject:
            message = f"the file is of subject {trial.subject!r}, not {subject!r}"
            problems.append(Problem(name, None, None, message))
        file_leg = trial.metadata.get("leg")
        if mapping is None and leg is not None and file_leg and file_leg != leg:
            message = f"the file is of the {file_leg} leg, not the {leg} leg asked for"
            problems.append(Problem(name, None, None, message))
        file_model = trial.metadata.get("exo_model")
        # Only a known exoskeleton conflicts: "none" (recorded without one) or free text not.
        known = file_model in EXO_MODELS
        if mapping is None and exo_model and known and file_model != exo_model:
            message = f"the file is of exoskeleton {file_model!r}, not the subject's {exo_model!r}"
            problems.append(Problem(name, None, None, message))
        problems.extend(_beyond_float32(name, trial))
    if problems == list(result.problems):
        return result
    return FileResult(
        result.name,
        None,
        tuple(problems),
        result.sample_rate_hz,
        result.jitter,
        result.resampled,
        result.samples,
        result.labels,
        result.warnings,
    )


def _beyond_float32(name: str, trial: Trial) -> list[Problem]:
    """Samples are stored as float32: larger finite values would become inf."""
    problems = []
    for column in ("thigh_angle_deg", "grf", "thigh_velocity_deg_s"):
        values = getattr(trial, column)
        if values is None:
            continue
        bad = np.flatnonzero(np.abs(values) > _FLOAT32_MAX)
        if len(bad):
            message = (
                f"sample {int(bad[0]) + 1} is beyond the float32 range (±3.4e38) "
                "samples are stored in"
            )
            problems.append(Problem(name, None, column, message))
    return problems


def _parse_exotune_csv(data: bytes, name: str) -> Trial:
    text, problem = decode(data, name)
    if problem is not None:
        raise TrialFormatError(problem.message, path=name, line=problem.line)
    return parse_trial(text or "", name=name)


def _read_parquet(data: bytes, name: str) -> Trial:
    from ...interchange.parquet import read_parquet_trial  # pyarrow only when needed

    return read_parquet_trial(data, name)


def _exotune_file(name: str, read: Callable[[], Trial]) -> FileResult:
    try:
        trial = read()
    except TrialFormatError as exc:
        return FileResult(name, None, (Problem(name, exc.line, exc.column, exc.message),))
    dt = np.diff(trial.time_s)
    dt0 = float(np.median(dt))
    jitter = float(np.max(np.abs(dt - dt0)) / dt0)
    return FileResult(
        name, trial, (), 1.0 / dt0, jitter, False, len(trial), label_count(trial.mode)
    )


def parse_files(
    files: Sequence[UploadedFile],
    *,
    mapping: ColumnMapping | None,
    leg: str | None,
    subject: str,
    exo_model: str | None = None,
    body_mass_kg: float | None = None,
    subject_known: bool = True,
) -> ImportReport:
    """Read every file; the report has one result per file, in the given order.

    More than MAX_IMPORT_SAMPLES samples in all stops the parsing (422): a Parquet file's
    row count is checked from its footer before it is decoded, every file after reading.
    """
    if not files:
        raise InvalidInputError("No files to import.")
    if len(files) > MAX_FILES:
        raise InvalidInputError(f"{len(files)} files in one import; at most {MAX_FILES}.")
    if leg is not None and leg not in MAPPING_LEGS:
        raise InvalidInputError(f"The leg must be 'left', 'right' or 'unknown', not {leg!r}.")
    if leg == UNKNOWN_LEG and mapping is None:
        raise InvalidInputError(
            "The leg 'unknown' is for recordings read with a mapping (imported as the right "
            "leg); exotune trial files name their own leg."
        )
    results: list[FileResult] = []
    total = 0
    for upload in files:
        if upload.name.lower().endswith(".parquet"):
            _check_budget(total + (_parquet_rows(upload.data) or 0), upload.name)
        result = parse_file(
            upload,
            mapping=mapping,
            leg=leg,
            subject=subject,
            exo_model=exo_model,
            body_mass_kg=body_mass_kg,
            subject_known=subject_known,
        )
        total += len(result.trial) if result.trial is not None else result.samples
        _check_budget(total, upload.name)
        results.append(result)
    return ImportReport(tuple(results))


def _check_budget(total: int, name: str) -> None:
    if total > MAX_IMPORT_SAMPLES:
        raise InvalidInputError(
            f"The files hold more than {MAX_IMPORT_SAMPLES} samples in all (reached at "
            f"{name[:60]}); import them in several smaller parts."
        )


def _parquet_rows(data: bytes) -> int | None:
    from ...interchange.parquet import parquet_rows  # pyarrow only when needed

    return parquet_rows(data)


def refusal(report: ImportReport) -> str:
    """The sentence of a refused import: how many problems, and the first ones."""
    problems = report.problems
    files = sum(1 for f in report.files if f.problems)
    shown = "; ".join(str(p) for p in problems[:PROBLEMS_IN_DETAIL])
    more = len(problems) - PROBLEMS_IN_DETAIL
    rest = f"; and {more} more (a dry run lists them all)" if more > 0 else ""
    head = f"{len(problems)} problem{'s' if len(problems) != 1 else ''}"
    return (
        f"Nothing was imported: {head} in {files} file{'s' if files != 1 else ''}: "
        f"{shown}{rest}" + ("" if (shown + rest).endswith(".") else ".")
    )


def import_files(
    session: Session,
    *,
    session_id: int,
    files: Sequence[UploadedFile],
    mapping: ColumnMapping | None,
    leg: str | None,
    dry_run: bool,
    user_id: int,
    actor: str,
) -> ImportOutcome:
    """Import files into an open session, all or none; a dry run only reports (one audit
    entry per stored trial)."""
    visit = open_session(session, session_id=session_id)
    subject = session.get_one(SubjectRow, visit.subject_id)
    report = parse_files(
        files,
        mapping=mapping,
        leg=leg,
        subject=subject.code,
        exo_model=subject.exo_model,
        body_mass_kg=subject.weight_kg,
    )
    digests = [file_digest(f.data) for f in files]
    if dry_run:
        return ImportOutcome(report, [], True, digests)
    if not report.ok:
        raise InvalidInputError(refusal(report))
    trials = []
    for upload, result, digest in zip(files, report.files, digests, strict=True):
        assert result.trial is not None  # report.ok
        trials.append(
            store_trial(
                session,
                visit=visit,
                parsed=result.trial,
                file_sha256=digest,
                file_bytes=len(upload.data),
                user_id=user_id,
                actor=actor,
            )
        )
    return ImportOutcome(report, trials, False, digests)
