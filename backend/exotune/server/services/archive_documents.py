"""The JSON documents of a subject zip, checked field by field before the import writes anything.

A zip is input from outside, like a request body: its manifest's SHA-256s show that no file
changed after the manifest was written, not who wrote either (docs/export.md), so every
field is checked here with the rules the API applies where it has them: the subject as
``POST /subjects`` checks it (``SubjectCreate``), device serials with the same code
pattern, label client ids as ``POST /labels`` does, statuses, methods and pairs against
the values the server writes. The threshold documents are checked later, as a proposal
(``archive_import``), since that needs the subject. The first problem is reported on one
line, ``<file>, <where>: <what>``, e.g. ``sessions.json, [0].trials[0].status: must be one
of 'recording', 'stopped', 'imported' (got 'bogus')``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
)

from ...core.trialio.samples import check_metadata_item
from ...core.tuning import METHODS
from ...core.types import Mode, Pair
from ..db.base import INT_MAX
from ..db.models import JOB_STATUSES, THRESHOLD_STATUSES
from ..errors import InvalidInputError
from ..schemas.common import CODE_HINT, CODE_PATTERN, Code
from ..schemas.labels import LabelCreate
from ..schemas.subjects import SubjectCreate
from ..schemas.trials import MAX_SAMPLE_RATE_HZ
from .codes import shown

TRIAL_STATUSES = ("recording", "stopped", "imported")
#: What made a threshold set: a tuning method, or a clinician's manual proposal.
SET_SOURCES = (*METHODS, "manual")
ALL_PAIRS = "all"  # a job that tunes the three pairs (services/jobs.py)
_ONE_LINE = r"^[^\x00-\x1f\x7f]+$"  # no control characters (line breaks, NUL, escapes)

Email = Annotated[str, Field(min_length=1, max_length=320, pattern=_ONE_LINE)]
Count = Annotated[int, Field(ge=0, le=INT_MAX)]
Number = Annotated[int, Field(ge=1, le=INT_MAX)]
Word = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^\w+$")]
ShortText = Annotated[str, Field(max_length=16, pattern=_ONE_LINE)]
Rate = Annotated[float, Field(gt=0, le=MAX_SAMPLE_RATE_HZ)]


def _one_of(value: str, allowed: Iterable[str]) -> str:
    options = tuple(allowed)
    if value not in options:
        raise ValueError(f"must be one of {', '.join(map(repr, options))} (got {shown(value)})")
    return value


def _pair(value: str) -> str:
    if value != ALL_PAIRS:
        try:
            Pair.parse(value)
        except ValueError:
            pairs = ", ".join(repr(p.value) for p in Pair)
            raise ValueError(f"must be a pair ({pairs}) or 'all' (got {shown(value)})") from None
    return value


def _unique(values: Iterable[Any], what: str) -> None:
    twice = [value for value, n in Counter(values).items() if n > 1]
    if twice:
        raise ValueError(f"{what} {twice[0]} appears twice")


class _Doc(BaseModel):
    # Strict: a number sent as text or a bool as 0/1 is refused, as in a request body.
    # Unknown fields are ignored: a newer exporter of the same format version may add some.
    model_config = ConfigDict(extra="ignore", strict=True, allow_inf_nan=False, frozen=True)


class SubjectDoc(SubjectCreate):
    """subject.json: the subject as ``POST /subjects`` takes it, and when it was created."""

    model_config = ConfigDict(extra="ignore")

    created_at: AwareDatetime


class ChunkDoc(_Doc):
    """A chunk's row; its payload is checked against ``content_hash`` on import."""

    seq: Count
    t0_s: float
    sample_rate_hz: Rate
    n_samples: Count
    columns: list[Word] = Field(min_length=1, max_length=16)
    content_hash: str = Field(pattern=r"^[0-9a-f]{64}$")
    received_at: AwareDatetime


class TrialDoc(_Doc):
    """A trial of a session, with its chunks."""

    number: Number
    status: str
    name: Annotated[str, Field(max_length=255, pattern=_ONE_LINE)] | None
    sample_rate_hz: Rate | None
    file_metadata: dict[str, str]
    label_revision: Count
    started_at: AwareDatetime
    stopped_at: AwareDatetime | None
    chunks: list[ChunkDoc]

    @field_validator("status")
    @classmethod
    def _status(cls, value: str) -> str:
        return _one_of(value, TRIAL_STATUSES)

    @field_validator("file_metadata")
    @classmethod
    def _metadata(cls, value: dict[str, str]) -> dict[str, str]:
        for key, text in value.items():
            check_metadata_item(key, text)  # what a trial file may hold: a word, one line
        return value

    @field_validator("chunks")
    @classmethod
    def _seqs(cls, value: list[ChunkDoc]) -> list[ChunkDoc]:
        _unique((c.seq for c in value), "chunk seq")
        return value


class SessionDoc(_Doc):
    """A session (a visit), its device by serial, its trials."""

    n: Number
    device_serial: Code | None
    created_by: Email | None
    started_at: AwareDatetime
    ended_at: AwareDatetime | None
    trials: list[TrialDoc]

    @field_validator("trials")
    @classmethod
    def _numbers(cls, value: list[TrialDoc]) -> list[TrialDoc]:
        _unique((t.number for t in value), "trial number")
        return value


class LabelEditDoc(_Doc):
    """One entry of a label's history (the snapshots are kept as they are)."""

    by: Email | None
    at: AwareDatetime
    before: dict[str, Any] | None
    after: dict[str, Any] | None


class LabelDoc(_Doc):
    """A label: its trial by session and number, its client id as the API takes one."""

    session: Number
    trial: Number
    client_id: Annotated[str, LabelCreate.model_fields["client_id"]]
    mode: Mode = Field(strict=False)  # from its JSON string
    pressed_t_s: float
    latency_correction_s: Annotated[float, LabelCreate.model_fields["latency_correction_s"]]
    t_s: float
    created_by: Email | None
    created_at: AwareDatetime
    deleted_at: AwareDatetime | None
    history: list[LabelEditDoc]


class ObservationDoc(_Doc):
    """One BO evaluation of a job."""

    iteration: Count
    x: list[float] = Field(max_length=16)
    y: float
    source: ShortText
    pair: str | None = Field(max_length=16)

    @field_validator("pair")
    @classmethod
    def _pair(cls, value: str | None) -> str | None:
        return None if value is None else _pair(value)


class JobDoc(_Doc):
    """A tuning job; trials named by key (``"<session>-<number>"``)."""

    n: Number
    method: str
    pair: str = Field(max_length=16)
    params: dict[str, Any]
    status: str
    progress: dict[str, Any]
    result: dict[str, Any] | None
    error: str | None = Field(max_length=10_000)
    label_revisions: dict[str, Count]
    stale: bool
    created_by: Email | None
    created_at: AwareDatetime
    started_at: AwareDatetime | None
    heartbeat_at: AwareDatetime | None
    finished_at: AwareDatetime | None
    observations: list[ObservationDoc]

    @field_validator("method")
    @classmethod
    def _method(cls, value: str) -> str:
        return _one_of(value, METHODS)

    @field_validator("pair")
    @classmethod
    def _pair(cls, value: str) -> str:
        return _pair(value)

    @field_validator("status")
    @classmethod
    def _status(cls, value: str) -> str:
        return _one_of(value, JOB_STATUSES)

    @field_validator("params")
    @classmethod
    def _trial_keys(cls, value: dict[str, Any]) -> dict[str, Any]:
        for name in ("train_trial_ids", "eval_trial_ids"):
            keys = value.get(name)
            if keys is not None and not (
                isinstance(keys, list) and all(isinstance(k, str) for k in keys)
            ):
                raise ValueError(f"{name} must be a list of trial keys such as '1-2'")
        return value

    @field_validator("observations")
    @classmethod
    def _iterations(cls, value: list[ObservationDoc]) -> list[ObservationDoc]:
        _unique((o.iteration for o in value), "iteration")
        return value


class JobRef(_Doc):
    """The job a threshold set came from, by its position in tuning_jobs.json."""

    n: Number


class SetDoc(_Doc):
    """A threshold set as the source had it: all but its document is information only."""

    version: Number
    status: str
    document: dict[str, Any]
    source_method: str
    metrics: dict[str, Any]
    created_by: Email | None
    created_at: AwareDatetime
    decided_by: Email | None
    decided_at: AwareDatetime | None
    decision_meaning: str | None = Field(max_length=4000)
    tuning_job: JobRef | None

    @field_validator("status")
    @classmethod
    def _status(cls, value: str) -> str:
        return _one_of(value, THRESHOLD_STATUSES)

    @field_validator("source_method")
    @classmethod
    def _source(cls, value: str) -> str:
        return _one_of(value, SET_SOURCES)


@dataclass(frozen=True)
class Documents:
    """The checked documents of a zip (audit.json stays in the zip: only its JSON is read)."""

    subject: SubjectDoc
    sessions: list[SessionDoc]
    labels: list[LabelDoc]
    jobs: list[JobDoc]
    sets: list[SetDoc]


DocT = TypeVar("DocT")


def _where(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _problem(error: Any) -> str:
    kind, ctx = error["type"], error.get("ctx") or {}
    if kind == "string_pattern_mismatch" and ctx.get("pattern") == CODE_PATTERN:
        message = f"must be {CODE_HINT}"
    else:
        message = str(error["msg"]).removeprefix("Value error, ")
        message = message[:1].lower() + message[1:]
    value = error.get("input")
    if kind not in ("missing", "value_error") and isinstance(value, str | int | float | bool):
        got = shown(value) if isinstance(value, str) else repr(value)
        message += f" (got {got})"
    return message


def _parse(name: str, data: bytes, kind: type[DocT] | Any) -> DocT:
    try:
        parsed: DocT = TypeAdapter(kind).validate_json(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        if first["type"] == "json_invalid":
            raise InvalidInputError(f"{name} is not valid JSON ({first['msg']}).") from None
        where = _where(tuple(first["loc"]))
        more = f" (and {exc.error_count() - 1} more problems)" if exc.error_count() > 1 else ""
        raise InvalidInputError(
            f"{name}, {where or 'the document'}: {_problem(first)}{more}."
        ) from None
    return parsed


def read_documents(files: dict[str, bytes]) -> Documents:
    """The zip's documents, every field checked (InvalidInputError on the first problem)."""
    _parse("audit.json", files["audit.json"], list[dict[str, Any]])
    docs = Documents(
        subject=_parse("subject.json", files["subject.json"], SubjectDoc),
        sessions=_parse("sessions.json", files["sessions.json"], list[SessionDoc]),
        labels=_parse("labels.json", files["labels.json"], list[LabelDoc]),
        jobs=_parse("tuning_jobs.json", files["tuning_jobs.json"], list[JobDoc]),
        sets=_parse("threshold_sets.json", files["threshold_sets.json"], list[SetDoc]),
    )
    for values, what, name in (
        ((s.n for s in docs.sessions), "session", "sessions.json"),
        ((j.n for j in docs.jobs), "tuning job", "tuning_jobs.json"),
        ((s.version for s in docs.sets), "threshold set version", "threshold_sets.json"),
    ):
        try:
            _unique(values, what)
        except ValueError as exc:
            raise InvalidInputError(f"{name}: {exc}.") from None
    return docs
