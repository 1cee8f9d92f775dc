"""A personalization run's scoreboard: each set on each trial of the session, against the labels.

One ``shadow_scores`` row per run × trial × set: the subject's approved set (role
``approved``; the Table I defaults, key ``defaults``, for a subject without one) and every
candidate the run's steps proposed (role ``candidate``), scored with the core offline
pipeline (``core.pipeline.evaluate``) on the trial's stored samples so far and its labels.
A row remembers the trial's ``label_revision`` and sample count it was scored at; the
scoreboard (:func:`scoreboard`) scores again every row that is missing or stale, so a label
created, changed or deleted, a trial stopped or marked labels-done, a new candidate, all
show at the next fetch. Rows are written by upsert on their unique key (concurrent fetches
write one row). Whoever changes what a row depends on sends ``scoreboard`` on the live socket
(:func:`notices`): the page fetches again.

The scores are those of ``core.accuracy`` (``report_dict``'s names): ``detected`` (correct
transitions), ``missed``, ``labelled`` (ground-truth transitions), ``false_switches``,
``wrong_mode_s`` and ``labelled_s``. "Unseen" trials are the session's scored trials the
current candidate did not train on; the verdict is ``core.tuning.proof.judge_untrained`` on
them, the approved set against the candidate, and ``ready_to_sign`` is its ``offered``. Each
earlier candidate still proposed gets the same proof on the trials its own step did not train
on (``earlier_candidates``): it stays approvable, and ``live_proof.live_verdict`` is what its
approval must acknowledge.
The offline pipeline takes the GRF reference as every other evaluation does (the set's, else
the trial's percentile); the live band (services/shadow.py) freezes it from the trial's first
seconds, so on a trial whose load grows later the two may differ by a few samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from ...core.accuracy import AccuracyReport
from ...core.pipeline import evaluate
from ...core.trial import Trial
from ...core.tuning.proof import judge_untrained
from ...core.types import ThresholdSet
from ...core.verdict import Verdict
from ..db.base import utcnow
from ..db.models import (
    LabelRow,
    PersonalizationRunRow,
    PersonalizationStepRow,
    SampleChunkRow,
    ShadowScoreRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
)
from ..errors import NotFoundError
from . import live
from .samples import active_labels, core_trial, load_samples
from .threshold_sets import approved_set_at
from .trial_rows import trials_missing_chunks

SCORE_KEYS = ("detected", "missed", "labelled", "false_switches", "wrong_mode_s", "labelled_s")


@dataclass(frozen=True)
class ScoredSet:
    """One set on the scoreboard: its key, role, thresholds and what it trained on."""

    key: str
    role: str
    set_id: int | None
    version: int | None
    step: int | None
    thresholds: ThresholdSet
    trained_on: frozenset[int]
    status: str | None = None  # the set's (None: Table I)


def scores_of(report: AccuracyReport) -> dict[str, Any]:
    """The scoreboard's numbers of an accuracy report (core.accuracy's names)."""
    overall = report.overall()
    return {
        "detected": overall.correct,
        "missed": overall.total - overall.correct,
        "labelled": overall.total,
        "false_switches": report.n_false_switches,
        "wrong_mode_s": report.wrong_mode_s,
        "labelled_s": report.labelled_s,
    }


def _totals(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = dict.fromkeys(SCORE_KEYS, 0)
    for row in rows:
        for key in SCORE_KEYS:
            out[key] += row[key]
    out["wrong_mode_s"] = float(out["wrong_mode_s"])
    out["labelled_s"] = float(out["labelled_s"])
    return out


def get_run(session: Session, *, run_id: int) -> PersonalizationRunRow:
    """The run with this id, or 404."""
    run = session.get(PersonalizationRunRow, run_id)
    if run is None:
        raise NotFoundError(f"There is no personalization run with id {run_id}.")
    return run


def scored_sets(session: Session, run: PersonalizationRunRow) -> tuple[ScoredSet, list[ScoredSet]]:
    """The approved set (or Table I) and every candidate of the run, oldest step first.

    "Approved" is the set approved when the run started: the one the device ran during it (an
    approval ends the run), so a run that ended by approving its candidate still compares the
    candidate with the set it replaced.
    """
    steps = list(
        session.scalars(
            select(PersonalizationStepRow)
            .where(PersonalizationStepRow.run_id == run.id)
            .order_by(PersonalizationStepRow.number)
        )
    )
    proposed = {s.threshold_set_id: s for s in steps if s.threshold_set_id is not None}
    approved_row = approved_set_at(session, subject_id=run.subject_id, moment=run.created_at)
    if approved_row is None:
        subject = session.get_one(SubjectRow, run.subject_id)
        approved = ScoredSet(
            "defaults",
            "approved",
            None,
            None,
            None,
            ThresholdSet.default(subject.exo_model),
            frozenset(),
        )
    else:
        approved = _scored(approved_row, "approved", proposed.get(approved_row.id))
    ids = list(proposed)
    if run.candidate_set_id is not None and run.candidate_set_id not in proposed:
        ids.append(run.candidate_set_id)
    candidates = []
    for set_id in ids:
        row = session.get_one(ThresholdSetRow, set_id)
        candidates.append(_scored(row, "candidate", proposed.get(set_id)))
    return approved, candidates


def _scored(row: ThresholdSetRow, role: str, step: PersonalizationStepRow | None) -> ScoredSet:
    return ScoredSet(
        f"set:{row.id}",
        role,
        row.id,
        row.version,
        None if step is None else step.number,
        ThresholdSet.from_dict(row.document),
        frozenset(step.trial_ids if step is not None else ()),
        row.status,
    )


@dataclass
class TrialFacts:
    """A trial of the session: its samples so far, whether it has labels, can be scored."""

    row: TrialRow
    n_samples: int
    labelled: bool
    scorable: bool


def session_trials(session: Session, session_id: int) -> list[TrialFacts]:
    """The session's trials by number, with their sample counts and whether they have labels."""
    trials = list(
        session.scalars(
            select(TrialRow).where(TrialRow.session_id == session_id).order_by(TrialRow.number)
        )
    )
    ids = [t.id for t in trials]
    counts = dict(
        session.execute(
            select(SampleChunkRow.trial_id, func.sum(SampleChunkRow.n_samples))
            .where(SampleChunkRow.trial_id.in_(ids))
            .group_by(SampleChunkRow.trial_id)
        ).all()
    )
    labelled = set(
        session.scalars(
            select(LabelRow.trial_id)
            .where(LabelRow.trial_id.in_(ids), LabelRow.deleted_at.is_(None))
            .distinct()
        )
    )
    gappy = trials_missing_chunks(session, ids)
    out = []
    for t in trials:
        n = int(counts.get(t.id) or 0)
        has_labels = t.id in labelled
        out.append(TrialFacts(t, n, has_labels, has_labels and n >= 2 and t.id not in gappy))
    return out


class SessionTrials:
    """Core trials of the session, loaded once per fetch."""

    def __init__(self, session: Session, subject: SubjectRow) -> None:
        self._session, self._subject = session, subject
        self._loaded: dict[int, Trial] = {}

    def get(self, trial: TrialRow) -> Trial:
        if trial.id not in self._loaded:
            samples = load_samples(self._session, trial=trial)
            labels = active_labels(self._session, trial_id=trial.id)
            metadata = {"subject": self._subject.code, "sample_rate_hz": repr(trial.sample_rate_hz)}
            self._loaded[trial.id] = core_trial(
                samples, labels, metadata=metadata, name=f"trial {trial.id}"
            )
        return self._loaded[trial.id]


def _upsert(session: Session, values: dict[str, Any]) -> None:
    """Insert a row, or update the one with its (run, trial, set) key."""
    dialect = session.get_bind().dialect.name
    insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
    statement = insert(ShadowScoreRow).values(**values)
    keys = ("run_id", "trial_id", "set_key")
    statement = statement.on_conflict_do_update(
        index_elements=list(keys),
        set_={k: statement.excluded[k] for k in values if k not in keys},
    )
    session.execute(statement)


def _scores(
    session: Session,
    run: PersonalizationRunRow,
    facts: TrialFacts,
    scored: ScoredSet,
    stored: dict[tuple[int, str], ShadowScoreRow],
    trials: SessionTrials,
    store: bool,
) -> dict[str, Any]:
    """One set's scores on one trial: the stored row when fresh, else scored (and upserted)."""
    trial = facts.row
    trained = trial.id in scored.trained_on
    row = stored.get((trial.id, scored.key))
    fresh = (
        row is not None
        and row.label_revision == trial.label_revision
        and row.n_samples == facts.n_samples
        and row.role == scored.role
        and row.trained_on == trained
        and row.threshold_set_id == scored.set_id
    )
    if row is not None and fresh:
        return dict(row.scores)
    try:
        scores = scores_of(evaluate([trials.get(trial)], scored.thresholds))
    except ValueError:  # e.g. no load yet on a trial's first samples: nothing to score
        scores = dict.fromkeys(SCORE_KEYS, 0) | {"wrong_mode_s": 0.0, "labelled_s": 0.0}
    if not store:
        return scores
    _upsert(
        session,
        {
            "run_id": run.id,
            "trial_id": trial.id,
            "set_key": scored.key,
            "role": scored.role,
            "threshold_set_id": scored.set_id,
            "trained_on": trained,
            "scores": scores,
            "label_revision": trial.label_revision,
            "n_samples": facts.n_samples,
            "updated_at": utcnow(),
        },
    )
    return scores


def scoreboard(session: Session, *, run_id: int, store: bool = True) -> dict[str, Any]:
    """The run's scoreboard (docs/api.md); stale or missing rows are scored first.

    ``store`` False (the report, a read): those rows are scored the same way but not written.
    """
    run = get_run(session, run_id=run_id)
    subject = session.get_one(SubjectRow, run.subject_id)
    approved, candidates = scored_sets(session, run)
    current = next((c for c in candidates if c.set_id == run.candidate_set_id), None)
    stored = {
        (r.trial_id, r.set_key): r
        for r in session.scalars(select(ShadowScoreRow).where(ShadowScoreRow.run_id == run.id))
    }
    trials = SessionTrials(session, subject)
    out_trials = []
    scored_trials: list[tuple[TrialFacts, list[dict[str, Any]]]] = []
    for facts in session_trials(session, run.session_id):
        rows = []
        if facts.scorable:
            for scored in (approved, *candidates):
                scores = _scores(session, run, facts, scored, stored, trials, store)
                rows.append(_row_json(scored, facts.row.id, scores))
            scored_trials.append((facts, rows))
        out_trials.append(
            {
                "trial_id": facts.row.id,
                "number": facts.row.number,
                "status": facts.row.status,
                "labelled": facts.labelled,
                "rows": rows,
            }
        )
    session.flush()
    proof = _proof(approved, current, scored_trials, trials) if current is not None else None
    earlier = [
        _candidate_json(c) | _proof(approved, c, scored_trials, trials)
        for c in candidates
        if c is not current and c.status == "proposed"
    ]
    return {
        "run_id": run.id,
        "approved": {"set_id": approved.set_id, "version": approved.version},
        "candidate": None if current is None else _candidate_json(current),
        "trials": out_trials,
        "unseen": _unseen_json([], current) if proof is None else proof["unseen"],
        "verdict": None if proof is None else proof["verdict"],
        "ready_to_sign": bool(proof is not None and proof["ready_to_sign"]),
        "earlier_candidates": earlier,
    }


def _candidate_json(scored: ScoredSet) -> dict[str, Any]:
    return {"set_id": scored.set_id, "version": scored.version, "step": scored.step}


def _proof(
    approved: ScoredSet,
    candidate: ScoredSet,
    scored_trials: list[tuple[TrialFacts, list[dict[str, Any]]]],
    trials: SessionTrials,
) -> dict[str, Any]:
    """A candidate's live proof: the scored trials its step did not train on, both sets' sums
    there, and ``judge_untrained`` on them (the approved set against the candidate)."""
    unseen = [(f, rows) for f, rows in scored_trials if f.row.id not in candidate.trained_on]
    verdict = _verdict_json(
        judge_untrained(
            [trials.get(f.row) for f, _ in unseen],
            approved.thresholds,
            candidate.thresholds,
            basis="live trials",
        )
    )
    return {
        "unseen": _unseen_json(unseen, candidate),
        "verdict": verdict,
        "ready_to_sign": bool(verdict["offered"]),
    }


def _unseen_json(
    unseen: list[tuple[TrialFacts, list[dict[str, Any]]]], candidate: ScoredSet | None
) -> dict[str, Any]:
    """The unseen trials' ids and both sets' sums over them (the approved row comes first)."""
    mine = (
        []
        if candidate is None
        else [next(r for r in rows[1:] if r["set_id"] == candidate.set_id) for _, rows in unseen]
    )
    return {
        "trial_ids": [f.row.id for f, _ in unseen],
        "approved": _totals([rows[0] for _, rows in unseen]),
        "candidate": _totals(mine),
    }


def _row_json(scored: ScoredSet, trial_id: int, scores: dict[str, Any]) -> dict[str, Any]:
    return {
        "role": scored.role,
        "set_id": scored.set_id,
        "trained_on": trial_id in scored.trained_on,
        **{k: scores[k] for k in SCORE_KEYS},
    }


def _verdict_json(verdict: Verdict) -> dict[str, Any]:
    return {
        "offered": verdict.offered,
        "reason": verdict.reason,
        "basis": verdict.basis,
        "regressions": list(verdict.regressions),
        "gains": list(verdict.gains),
    }


def notices(session: Session, *, trial_id: int) -> list[tuple[int, dict[str, Any]]]:
    """The ``scoreboard`` messages a change to this trial's labels or status sends.

    To the trial's own socket and the sockets of its session's recording trials (the live
    page watches the trial under way), for every run of the session.
    """
    trial = session.get(TrialRow, trial_id)
    if trial is None:
        return []
    run_ids = list(
        session.scalars(
            select(PersonalizationRunRow.id).where(
                PersonalizationRunRow.session_id == trial.session_id
            )
        )
    )
    if not run_ids:
        return []
    recording = set(
        session.scalars(
            select(TrialRow.id).where(
                TrialRow.session_id == trial.session_id, TrialRow.status == "recording"
            )
        )
    )
    targets = sorted({trial_id} | recording)
    return [(t, live.scoreboard(run_id)) for run_id in run_ids for t in targets]
