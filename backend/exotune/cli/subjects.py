"""``exotune subjects create|list|show``: the subjects of the configured database.

Like the other server commands they call the services of ``/api/v1/subjects`` in one
transaction (:func:`~exotune.cli.common.database`), never the HTTP API: ``create`` validates
its options with the body of ``POST /subjects`` (``SubjectCreate``), needs a clinician or
admin as ``--as``, and records the same ``subject.created`` audit entry; ``list`` and
``show`` print what ``GET /subjects`` and ``GET /subjects/{id}`` answer, ``show`` with the
subject's sessions and threshold sets. With ``--json`` each prints the API's objects. The
server stack is imported inside each command, so that the other commands start without it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from datetime import datetime
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from ..core.types import EXO_MODELS
from .common import (
    JsonOpt,
    UsageError,
    as_user,
    database,
    emit_json,
    new_subject,
    stdout,
    subject_code,
    user_errors,
)

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

subjects_app = typer.Typer(
    help="Subjects (pseudonymous codes): create, list, show.", no_args_is_help=True
)

#: Rows asked of a service at a time when a command shows them all.
PAGE = 100
#: The longest ``--q`` (``GET /subjects?q=`` takes up to 64 characters, a code's length).
MAX_QUERY = 64


@subjects_app.command("create")
def create_cmd(
    code: Annotated[
        str, typer.Option("--code", help="The subject's pseudonymous code.", show_default=False)
    ],
    exo: Annotated[
        str,
        typer.Option(
            "--exo", help="Its exoskeleton: ewalk, autonomyo or other.", show_default=False
        ),
    ],
    as_email: Annotated[
        str,
        typer.Option(
            "--as", help="The clinician or admin recorded as its creator.", show_default=False
        ),
    ],
    height_cm: Annotated[
        float | None, typer.Option("--height-cm", help="Body height in cm.", show_default=False)
    ] = None,
    weight_kg: Annotated[
        float | None,
        typer.Option(
            "--weight-kg", help="Body mass in kg (a GRF in %BW needs it).", show_default=False
        ),
    ] = None,
    notes: Annotated[
        str | None,
        typer.Option("--notes", help="Free text; no identifying data.", show_default=False),
    ] = None,
    json_mode: JsonOpt = False,
) -> None:
    """Create a subject, as POST /api/v1/subjects does (its rules, its audit entry)."""
    from ..server.db.engine import transaction
    from ..server.errors import ConflictError
    from ..server.schemas.subjects import SubjectOut
    from ..server.services.audit import actor_of
    from ..server.services.subjects import create_subject, subject_view

    with user_errors():
        subject_code(code, option="--code", new=True)
        subject_in = new_subject(
            code,
            exo_model=exo,
            weight_kg=weight_kg,
            height_cm=height_cm,
            notes=notes,
            code_option="--code",
        )
        with database() as sessions, transaction(sessions) as session:
            actor = actor_of(user=as_user(session, as_email, creating_subject=True))
            try:
                row = create_subject(session, subject_in=subject_in, actor=actor)
            except ConflictError as exc:
                raise UsageError(
                    f"{exc.message} `exotune subjects show {code}` shows it."
                ) from None
            out = SubjectOut.model_validate(subject_view(session, subject=row))
    if json_mode:
        emit_json(out.model_dump(mode="json"))
        return
    stdout.print(
        f"created subject {escape(out.code)} (id {out.id}, {escape(out.exo_model)}) as "
        f"{escape(actor)}",
        highlight=False,
        soft_wrap=True,
    )


@subjects_app.command("list")
def list_cmd(
    q: Annotated[
        str | None,
        typer.Option(
            "--q", help="Only codes that contain this text (any case).", show_default=False
        ),
    ] = None,
    json_mode: JsonOpt = False,
) -> None:
    """List subjects by code with their summaries, as GET /api/v1/subjects does."""
    from ..server.db.engine import transaction
    from ..server.schemas.subjects import SubjectOut
    from ..server.services.subjects import list_subjects, views

    with user_errors():
        if q is not None and len(q) > MAX_QUERY:
            raise UsageError(f"--q is part of a code: at most {MAX_QUERY} characters")
        with database() as sessions, transaction(sessions) as session:
            rows = _every(lambda offset: list_subjects(session, q=q, limit=PAGE, offset=offset))
            found = [SubjectOut.model_validate(v) for v in views(session, rows, accuracy=True)]
    if json_mode:
        emit_json([s.model_dump(mode="json") for s in found])
    else:
        stdout.print(_subjects_table(found, q))


@subjects_app.command("show")
def show_cmd(
    code: Annotated[str, typer.Argument(help="The subject's code.", show_default=False)],
    json_mode: JsonOpt = False,
) -> None:
    """Show one subject: its summary (GET /subjects/{id}), sessions and threshold sets."""
    from ..server.db.engine import transaction
    from ..server.errors import NotFoundError
    from ..server.schemas.subjects import SubjectOut
    from ..server.schemas.threshold_sets import ThresholdSetOut
    from ..server.schemas.trials import SessionListItem
    from ..server.services.subjects import get_subject_by_code, subject_view
    from ..server.services.threshold_sets import list_sets, set_views

    with user_errors():
        with database() as sessions, transaction(sessions) as session:
            try:
                row = get_subject_by_code(session, code=code)
            except NotFoundError as exc:
                raise UsageError(f"{exc.message} `exotune subjects list` shows them.") from None
            subject = SubjectOut.model_validate(subject_view(session, subject=row, accuracy=True))
            visits = [SessionListItem.model_validate(v) for v in _sessions_of(session, subject.id)]
            sets = [
                ThresholdSetOut.model_validate(v)
                for v in set_views(session, list_sets(session, subject_id=subject.id))
            ]
    if json_mode:
        emit_json(
            {
                "subject": subject.model_dump(mode="json"),
                "sessions": [v.model_dump(mode="json") for v in visits],
                "threshold_sets": [s.model_dump(mode="json") for s in sets],
            }
        )
        return
    stdout.print(_subject_table(subject, len(visits)))
    stdout.print(_sessions_table(visits) if visits else "no sessions")
    stdout.print(_sets_table(sets) if sets else _no_sets(subject.exo_model))


def _no_sets(exo_model: str) -> str:
    """What a subject without threshold sets runs on."""
    if exo_model in EXO_MODELS:
        return f"no threshold sets: its devices run the Table I defaults of {exo_model}"
    return f"no threshold sets ({escape(exo_model)} has no Table I defaults)"


def _every(page: Callable[[int], Sequence[Any]]) -> list[Any]:
    """Every row of a paged service call, page by page."""
    found: list[Any] = []
    while True:
        rows = page(len(found))
        found.extend(rows)
        if len(rows) < PAGE:
            return found


def _sessions_of(session: Session, subject_id: int) -> list[dict[str, Any]]:
    from ..server.services.sessions import list_sessions

    return _every(
        lambda offset: list_sessions(session, subject_id=subject_id, limit=PAGE, offset=offset)
    )


def _when(value: datetime | None) -> str:
    """A stored time (UTC) to the minute, or '—'."""
    return "—" if value is None else f"{value:%Y-%m-%d %H:%M} UTC"


def _number(value: float | None, unit: str) -> str:
    return "—" if value is None else f"{value:g} {unit}"


def _approved(version: int | None) -> str:
    """'v3', or 'Table I defaults' when nothing is approved."""
    return "Table I defaults" if version is None else f"v{version}"


def _accuracy(found: Any) -> str:
    """What the device runs over every labelled trial, with what the user feels, and its basis.

    '85.7 % (6/7), 1 false switch, 9.8 s in a wrong mode (approved v2 over 5 labelled trials)'
    or '—' (the dashboard's words: frontend/js/tuning/terms.js accuracyText, accuracyBasis).
    """
    if found is None or found.accuracy is None:
        return "—"
    switches = f"{found.false_switches} false switch{'' if found.false_switches == 1 else 'es'}"
    wrong = f"{found.wrong_mode_s:.1f} s in a wrong mode"
    ran = "Table I defaults" if found.set == "table_i" else f"approved v{found.version}"
    basis = f"{ran} over {found.trials} labelled trial{'' if found.trials == 1 else 's'}"
    return (
        f"{found.accuracy:.1f} % ({found.detected}/{found.labelled}), {switches}, {wrong} ({basis})"
    )


def _subjects_table(found: Sequence[Any], q: str | None) -> Table:
    """One row per subject: its facts and its summary."""
    title = f"{len(found)} subject(s)" + (f" whose code contains {escape(repr(q))}" if q else "")
    table = Table(title=title)
    for name, justify in (
        ("code", "left"),
        ("exo", "left"),
        ("height", "right"),
        ("weight", "right"),
        ("trials", "right"),
        ("labelled", "right"),
        ("last trial", "left"),
        ("approved", "left"),
        ("accuracy", "right"),
        ("proposed", "right"),
    ):
        table.add_column(name, justify=justify)  # type: ignore[arg-type]
    for s in found:
        table.add_row(
            escape(s.code),
            escape(s.exo_model),
            _number(s.height_cm, "cm"),
            _number(s.weight_kg, "kg"),
            str(s.trial_count),
            str(s.labelled_trial_count),
            _when(s.last_trial_at or s.last_session_at),
            _approved(s.approved_version),
            _accuracy(s.accuracy),
            str(s.proposed_count),
        )
    return table


def _subject_table(s: Any, session_count: int) -> Table:
    """The subject's fields and summary, one per row."""
    table = Table(title=f"Subject {escape(s.code)}", show_header=False)
    table.add_column("field")
    table.add_column("value")
    for name, value in (
        ("id", str(s.id)),
        ("exoskeleton", escape(s.exo_model)),
        ("height", _number(s.height_cm, "cm")),
        ("weight", _number(s.weight_kg, "kg")),
        ("notes", escape(s.notes) if s.notes else "—"),
        ("created", _when(s.created_at)),
        ("sessions", str(session_count)),
        ("last session", _when(s.last_session_at)),
        ("trials", f"{s.trial_count} ({s.labelled_trial_count} labelled)"),
        ("last trial", _when(s.last_trial_at)),
        ("approved thresholds", _approved(s.approved_version)),
        ("accuracy (all labelled trials)", _accuracy(s.accuracy)),
        ("proposals awaiting approval", str(s.proposed_count)),
    ):
        table.add_row(name, value)
    return table


def _sessions_table(visits: Sequence[Any]) -> Table:
    """The subject's sessions, newest first."""
    table = Table(title="Sessions")
    for name in ("id", "started", "ended", "device", "trials"):
        table.add_column(name, justify="right" if name in ("id", "trials") else "left")
    for v in visits:
        table.add_row(
            str(v.id),
            _when(v.started_at),
            _when(v.ended_at) if v.ended_at else "open",
            escape(v.device_serial) if v.device_serial else "—",
            str(v.trial_count),
        )
    return table


def _sets_table(sets: Sequence[Any]) -> Table:
    """The subject's threshold sets, newest version first, with who proposed and decided."""
    table = Table(title="Threshold sets")
    for name in ("version", "status", "method", "proposed", "by", "decided", "by "):
        table.add_column(name, justify="right" if name == "version" else "left")
    for t in sets:
        table.add_row(
            f"v{t.version}",
            t.status,
            escape(t.source_method),
            _when(t.created_at),
            escape(t.created_by_email or ("tuning job" if t.tuning_job_id else "—")),
            _when(t.decided_at),
            escape(t.decided_by_email or "—"),
        )
    return table
