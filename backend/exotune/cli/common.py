"""What every ``exotune`` command module needs: consoles, usage errors, JSON, the database.

Every command prints a readable rich table on a terminal, or with ``--json`` one JSON
document on stdout (:func:`emit_json`; shapes in docs/cli.md). Errors a user can cause (bad
files, bad options) print one ``error: …`` line on stderr and exit 2 (:func:`user_errors`).

The command modules import this one; it imports none of them (tests/cli/test_cli_layering.py).
The server stack (SQLAlchemy, the settings, the services) is imported inside the functions
that use it, here and in the command modules: the research commands and the device client
start without loading it. The numeric stack (numpy, scipy, scikit-learn, scikit-optimize and
the core modules built on them) is imported inside the commands too: ``exotune --help`` and
``exotune <group> --help`` load typer, rich and :mod:`exotune.core.types` only
(tests/cli/test_startup_imports.py; docs/cli.md, "Start-up").
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
import typer.core
from rich.console import Console, ConsoleDimensions
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ..core.types import EXO_MODELS, ThresholdSet

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

    from ..core.accuracy import AccuracyConfig, Counts
    from ..core.trial import Trial
    from ..server.db.models import UserRow
    from ..server.schemas.subjects import SubjectCreate
    from ..server.settings import Settings

#: How wide output that is not a terminal (a pipe, a file) is when ``COLUMNS`` does not say:
#: wider than any table, so that each is printed whole at its own width.
UNBOUNDED_WIDTH = 10_000


class WideOffTerminal(Console):
    """A rich console as wide as its content when it writes to no terminal.

    On a terminal it is the terminal's width, and ``COLUMNS`` (or ``width=``) sets it
    anywhere. Only elsewhere it differs from rich's console, whose fallback of 80 columns
    cut the tables of a pipe or a file (the import table lost its last columns, issue 18):
    here nothing is cut or wrapped, each line is as long as it needs.
    """

    @property
    def size(self) -> ConsoleDimensions:
        """The terminal's size, ``COLUMNS``' width, or :data:`UNBOUNDED_WIDTH` off a terminal."""
        size = super().size
        given = self._width is not None or self._environ.get("COLUMNS", "").isdigit()
        if given or self.is_terminal:
            return size
        return ConsoleDimensions(UNBOUNDED_WIDTH, size.height)

    @size.setter
    def size(self, new_size: tuple[int, int]) -> None:
        self._width, self._height = new_size


stdout = WideOffTerminal()
stderr = WideOffTerminal(stderr=True)

ExoOpt = Annotated[str, typer.Option("--exo", help=f"Exoskeleton model: {', '.join(EXO_MODELS)}.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document on stdout.")]
EarlyOpt = Annotated[
    float,
    typer.Option(
        "--early-s",
        help="A switch up to this many seconds before the label still counts as detected.",
    ),
]
LateOpt = Annotated[
    float,
    typer.Option(
        "--late-strides",
        help="A switch up to this many gait cycles (median HS-HS) after the label counts.",
    ),
]
FilesArg = Annotated[
    list[Path], typer.Argument(help="exotune trial CSV files.", show_default=False)
]


class UsageError(ValueError):
    """A bad option value, reported like a bad file."""


def _flags_take_no_value() -> None:
    """Rich help without a type beside a flag.

    typer (0.2x) prints ``--help <bool>`` and ``--realtime <bool>`` in the type column, which
    reads as if the flag took a value (``--realtime true``); a flag shows no type here, every
    other option its type as typer shows it.
    """
    shown = typer.core.TyperOption.display_type_rich

    def display_type_rich(self: typer.core.TyperOption, ctx: Any) -> str | None:
        return None if self.is_flag else shown(self, ctx)

    typer.core.TyperOption.display_type_rich = display_type_rich  # type: ignore[method-assign]


_flags_take_no_value()


def accuracy_config(early_s: float, late_strides: float) -> AccuracyConfig:
    """The accuracy window of ``--early-s`` / ``--late-strides``; a bad value is a usage error."""
    from ..core.accuracy import AccuracyConfig  # the numeric stack: imported on use

    try:
        return AccuracyConfig(early_s=early_s, late_strides=late_strides)
    except ValueError as exc:
        raise UsageError(
            str(exc).replace("early_s", "--early-s").replace("late_strides", "--late-strides")
        ) from None


def subject_code(value: str, *, option: str = "--subject", new: bool = False) -> str:
    """The code of ``option`` if it is one the API accepts; a usage error otherwise.

    ``new``: the code of a subject to create (the error then says to choose another).
    """
    from ..server.schemas.common import CODE_HINT  # the server stack: imported on use
    from ..server.services.codes import is_code, shown

    if not is_code(value):
        fix = (
            "choose one that is"
            if new
            else "a subject an older exotune stored with such a code is renamed first "
            "(PATCH /api/v1/subjects/{id})"
        )
        raise UsageError(f"{option} {shown(value)} is not a subject code ({CODE_HINT}); {fix}")
    return value


#: The options that give each field of a new subject (the body of POST /subjects).
SUBJECT_OPTIONS = {
    "code": "--subject",
    "exo_model": "--exo",
    "weight_kg": "--weight-kg",
    "height_cm": "--height-cm",
    "notes": "--notes",
}


def new_subject(
    code: str,
    *,
    exo_model: str,
    weight_kg: float | None = None,
    height_cm: float | None = None,
    notes: str | None = None,
    code_option: str = SUBJECT_OPTIONS["code"],
) -> SubjectCreate:
    """A subject to create, validated as ``POST /api/v1/subjects`` validates its body.

    A bad value is a usage error naming its option (``--weight-kg: …``; the code's is
    ``code_option``).
    """
    from pydantic import ValidationError  # the server stack: imported on use

    from ..server.schemas.subjects import SubjectCreate

    options = SUBJECT_OPTIONS | {"code": code_option}
    body = {"code": code, "exo_model": exo_model, "weight_kg": weight_kg, "height_cm": height_cm}
    try:
        return SubjectCreate.model_validate(body | {"notes": notes})
    except ValidationError as exc:
        messages = []
        for error in exc.errors():
            field = str(error["loc"][0]) if error["loc"] else ""
            messages.append(f"{options.get(field, field)}: {error['msg']}")
        raise UsageError("; ".join(messages)) from None


def as_user(session: Session, email: str, *, creating_subject: bool = False) -> UserRow:
    """The active user of ``--as EMAIL``; creating a subject needs the clinician role, as
    ``POST /api/v1/subjects`` does."""
    from ..server.authz import has_role  # the server stack: imported on use
    from ..server.services.users import get_by_email, normalize_email

    user = get_by_email(session, normalize_email(email))
    if user is None:
        raise UsageError(f"--as {email}: there is no user with this email")
    if not user.active:  # the API refuses a deactivated account's every request
        raise UsageError(f"--as {email}: this account is deactivated; act as an active user")
    if creating_subject and not has_role(user, "clinician"):
        raise UsageError(
            f"--as {email}: creating a subject needs the clinician role or higher (as POST "
            f"/api/v1/subjects does); this user is {user.role}"
        )
    return user


def window_dict(window: AccuracyConfig) -> dict[str, float]:
    """The accuracy window as it appears in ``--json`` output."""
    return {"early_s": window.early_s, "late_strides": window.late_strides}


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn errors a user can cause into one stderr line and exit code 2.

    The core's errors (a bad trial file's TrialFormatError, TrainingError,
    MisalignmentError) are ValueErrors, as UsageError is: one clause catches them without
    importing the modules that define them.
    """
    try:
        yield
    except ValueError as exc:
        stderr.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename else ""
        message = escape(f"{exc.strerror or exc}{where}")
        stderr.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None


def progress(json_mode: bool) -> Progress:
    """A progress bar on stderr, shown only on a terminal and never in --json mode."""
    return Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=stderr,
        transient=True,
        disable=json_mode or not stderr.is_terminal,
    )


def jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays, enums and non-finite floats into plain JSON values."""
    if isinstance(value, Mapping):
        return {str(jsonable(k)): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    # A numpy value exists only once numpy is imported: no import of it here for a command
    # whose values are plain.
    np = sys.modules.get("numpy")
    if np is not None and isinstance(value, np.ndarray):
        return [jsonable(v) for v in value.tolist()]
    if isinstance(value, Enum):
        return value.value
    if np is not None and isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def emit_json(data: Any) -> None:
    """Write one JSON document to stdout (NaN/inf become null)."""
    sys.stdout.write(json.dumps(jsonable(data), indent=2) + "\n")


def fmt_pct(counts: Counts) -> str:
    """'93.3 % (14/15)' or '—' when there is nothing to count."""
    if not counts.total:
        return "—"
    return f"{counts.accuracy:5.1f} % ({counts.correct}/{counts.total})"


def check_exo(exo: str) -> str:
    """Validate an --exo value."""
    key = exo.strip().lower()
    if key not in EXO_MODELS:
        raise UsageError(f"--exo must be one of {', '.join(EXO_MODELS)}, got {exo!r}")
    return key


def load_thresholds(path: Path | None, exo: str) -> ThresholdSet:
    """The thresholds of --thresholds FILE, or the paper's defaults for the exoskeleton."""
    if path is None:
        return ThresholdSet.default(exo)
    try:
        thresholds = ThresholdSet.from_json(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise UsageError(f"{path}: {exc}") from None
    if thresholds.exo_model != exo:
        raise UsageError(
            f"{path} holds thresholds for {thresholds.exo_model!r} but --exo is {exo!r}; "
            f"pass --exo {thresholds.exo_model}"
        )
    return thresholds.validate()


def read_trials(files: Sequence[Path], json_mode: bool, label: str = "reading") -> list[Trial]:
    """Read trial files with a progress bar; the first bad file stops with its error."""
    from ..core import trialio  # the numeric stack: imported on use

    if not files:
        raise UsageError("no trial files given")
    trials = []
    with progress(json_mode) as bar:
        task = bar.add_task(label, total=len(files))
        for path in files:
            trials.append(trialio.read_trial(path))
            bar.advance(task)
    return trials


def require_labels(trials: Sequence[Trial]) -> None:
    """Refuse trials without ground truth where it is needed."""
    unlabelled = [t.name for t in trials if not t.is_labelled]
    if unlabelled:
        raise UsageError(
            "these trials have no ground-truth 'mode' column (or it is blank): "
            + ", ".join(unlabelled)
        )


def redacted(url: str) -> str:
    """A database URL without its password, for messages."""
    from sqlalchemy.engine import make_url  # the server stack: imported on use (docstring)

    return make_url(url).render_as_string(hide_password=True)


@contextmanager
def database(settings: Settings | None = None) -> Iterator[sessionmaker[Session]]:
    """Sessions on the configured database, its schema current; AppErrors become usage errors.

    The server commands call the services in one transaction on these sessions, like a
    request does, never the HTTP API. The embedded SQLite database is upgraded first (as
    ``exotune serve`` does); another database must have been upgraded with ``exotune db
    upgrade``.
    """
    # The server stack: imported on use (module docstring).
    from sqlalchemy.exc import OperationalError

    from ..server.db.engine import make_engine, session_factory
    from ..server.db.migrate import is_current, upgrade
    from ..server.errors import AppError
    from ..server.settings import Settings

    settings = settings or Settings()
    engine = make_engine(settings)
    try:
        if settings.is_embedded:
            upgrade(engine)
        elif not is_current(engine):
            raise UsageError("the database schema is not current; run `exotune db upgrade` first")
        yield session_factory(engine)
    except OperationalError as exc:
        where = redacted(settings.effective_database_url)
        raise UsageError(f"cannot use the database {where}: {exc.orig or exc}") from None
    except AppError as exc:
        raise UsageError(exc.message) from None
    finally:
        engine.dispose()
