"""Build one subject's report: gather the data, draw the figures, fill the Jinja2 template."""

from __future__ import annotations

import hashlib
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass
from datetime import datetime
from functools import cache
from typing import Any

from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ... import __version__
from ..db.base import utcnow
from ..db.models import AuditEventRow, SampleChunkRow, SubjectRow
from ..services.subjects import get_subject
from . import data
from .evidence import evidence, finished_jobs, job_table
from .figures import evidence_figure, history_figure, trajectories_figure
from .runs import PROOF_ROWS, personalization_runs, runs_version


@dataclass(frozen=True)
class Report:
    """A rendered report: the HTML, what names it, and a key of its content."""

    html: str
    code: str
    generated_at: datetime
    content_key: str  # a hash of the HTML (stamped to the minute): the PDF cache's key

    @property
    def filename_stem(self) -> str:
        """``exotune-report-<CODE>-<date>``."""
        code = re.sub(r"[^A-Za-z0-9._-]", "_", self.code)  # safe in a header and a file name
        return f"exotune-report-{code}-{self.generated_at:%Y-%m-%d}"


@cache
def _environment() -> Environment:
    env = Environment(
        loader=PackageLoader("exotune.server", "report/templates"),
        autoescape=select_autoescape(("html",), default_for_string=True),
        undefined=StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = _num
    env.filters["utc"] = _utc
    return env


def _num(value: Any, digits: int = 1) -> str:
    """A number with ``digits`` decimals, an en dash for none."""
    if value is None:
        return "–"
    return f"{float(value):.{digits}f}"


def _utc(at: datetime | None) -> str:
    return "–" if at is None else f"{at:%Y-%m-%d %H:%M} UTC"


def context(session: Session, *, subject: SubjectRow) -> dict[str, Any]:
    """Everything the template shows of ``subject`` (the generation time aside)."""
    visits = data.sessions_and_trials(session, subject=subject)
    loaded = data.labelled_trials(session, subject=subject)
    trial_ids = [trial_id for trial_id, _ in loaded]
    history = data.threshold_history(session, subject=subject)
    modes, trajectory_problems = data.mode_trajectories(session, subject=subject, loaded=loaded)
    jobs = finished_jobs(session, subject=subject)
    pairs = evidence(session, jobs=jobs)
    lines = {v["id"]: v["live_proof"] for v in history["versions"] if v["live_proof"]}
    return {
        "subject": {"id": subject.id, "code": subject.code, "exo_model": subject.exo_model},
        "version": __version__,
        "sessions": visits,
        "n_trials": sum(len(v["trials"]) for v in visits),
        "n_labelled": len(loaded),
        "accuracy": data.accuracy(session, subject=subject, trial_ids=trial_ids),
        "history": history,
        "history_svg": history_figure(history),
        "modes": modes,
        "trajectories_svg": trajectories_figure(modes) if loaded and modes else None,
        "trajectory_problems": trajectory_problems,
        "jobs": job_table(session, jobs),
        "evidence": [{"pair": p.pair.value, "item": p, "svg": evidence_figure(p)} for p in pairs],
        "runs": personalization_runs(session, subject=subject, approval_lines=lines),
        "proof_rows": PROOF_ROWS,
    }


def data_version(session: Session, *, subject_id: int) -> tuple[Any, ...]:
    """What changes whenever the subject's report can change (404 for an unknown subject).

    Every write the report reads is audited (sessions, trials, labels, threshold sets, jobs,
    subjects, users) except sample chunks and the scoreboard's stored scores: the newest
    audit entry, the newest chunk and the subject's runs, steps and scores
    (``runs.runs_version``) stand for all of them. Conservative: a write about another
    subject changes it too.
    """
    subject = get_subject(session, subject_id=subject_id)
    audit_id = session.scalar(select(func.max(AuditEventRow.id)))
    chunks = session.execute(
        select(func.max(SampleChunkRow.id), func.count(SampleChunkRow.id))
    ).one()
    runs = runs_version(session, subject_id=subject.id)
    return (subject.id, subject.code, subject.created_at, audit_id, *chunks, *runs)


def render(values: dict[str, Any], *, code: str) -> Report:
    """Fill the template with ``values``, stamped with the time now."""
    template = _environment().get_template("report.html")
    css = _environment().get_template("report.css").render()
    now = utcnow()
    html = template.render(values | {"css": css, "generated_at": now})
    return Report(html, code, now, hashlib.sha256(html.encode()).hexdigest())


def build_report(session: Session, *, subject_id: int, cache: ReportCache | None = None) -> Report:
    """The subject's report as one self-contained HTML document (404 for an unknown id).

    With ``cache`` the data and figures are gathered again only when ``data_version``
    changed; the document is stamped with the time of each call either way.
    """
    subject = get_subject(session, subject_id=subject_id)
    if cache is None:
        return render(context(session, subject=subject), code=subject.code)
    return render(cache.context(session, subject=subject), code=subject.code)


class ReportCache:
    """The last report contents an app gathered, by ``data_version`` (a reload, HTML then PDF)."""

    size = 8

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.values: OrderedDict[tuple[Any, ...], dict[str, Any]] = OrderedDict()

    def context(self, session: Session, *, subject: SubjectRow) -> dict[str, Any]:
        """The template values of the subject's current data: gathered again when it changed."""
        key = data_version(session, subject_id=subject.id)
        with self.lock:
            if key in self.values:
                self.values.move_to_end(key)
                return self.values[key]
        values = context(session, subject=subject)
        with self.lock:
            self.values[key] = values
            while len(self.values) > self.size:
                self.values.popitem(last=False)
        return values
