"""Issue 16 acceptance on a small cohort: what a proposal offered for signing does on unseen trials.

The full evidence is ``benchmarks/reproduce.py`` → ``docs/reproduction.md`` sections 6-7 (seeds 0
and 1, both exoskeletons, every outlier kind, light-seat subjects). Here, seed 0: the first four
eWalk outliers (one per kind), autonomyo's SIM-005 (misaligned: the subject whose GSA proposal
harms with the guarded J when nothing gates it), an eWalk light-seat subject and a typical one;
and eWalk's SIM-008 (slow sit), whose offered SBA proposal harmed on a new trial until SBA's
margin step (``core/tuning/sba_margin.py``) moved its S-W off the subject's own stand-ups.
Each has the 5 protocol trials (tuning trains on 1-2, the proof judges on 3-5) and 5 new trials
that neither the search nor the proof sees. SBA and GSA tune all three pairs (``tune_pairs``, as
``exotune tune --pair all``); BO tunes the outliers' affected pair and all pairs of the other two
(BO costs about 1.5 s a pair).

These tests can fail. Without the proof gate (``Verdict.offered`` returning ``changed``, so every
proposal is offered and chained) both no-harm tests fail on autonomyo SIM-005, with the guarded J
(its GSA W-SA/SA-W loses 2 detections and adds false switches on trials 3-5, and loses 6
detections on the new trials) and with the strict J (its GSA W-S/S-W loses 1 and 3). With the
gate and the guarded J they pass — the gate, not the objective, keeps the harm out — and BO's own
search then finds the small-step-descent basin, so that strict xfail fails.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import pytest
from threadpoolctl import threadpool_limits

from exotune.core.accuracy import AccuracyReport, lost_detections
from exotune.core.pipeline import ProcessedTrial, evaluate, process_trial
from exotune.core.sim import OUTLIER_KINDS, simulate_cohort
from exotune.core.tuning import MultiPairResult, TuningError, TuningResult, tune, tune_pairs
from exotune.core.types import Pair, ThresholdSet
from exotune.core.verdict import Verdict

SEED = 0
N_PROTOCOL, N_NEW = 5, 5
AFFECTED = {
    "low_stair_flexion": Pair.STAIR_ASCENT,
    "small_step_descent": Pair.STAIR_DESCENT,
    "slow_sit": Pair.SIT,
    "misaligned": Pair.STAIR_ASCENT,
}
#: (exo, cohort, how many to simulate, which of them to keep (1-based)).
COHORTS = (
    ("ewalk", "outlier", 8, (1, 2, 3, 4)),
    ("autonomyo", "outlier", 5, (5,)),
    ("ewalk", "light_seat", 1, (1,)),
    ("ewalk", "typical", 1, (1,)),
)


@dataclass(frozen=True)
class Subject:
    exo: str
    code: str
    kind: str  # outlier kind, "light_seat" or "typical"
    protocol: list[ProcessedTrial]
    new: list[ProcessedTrial]

    @property
    def name(self) -> str:
        return f"{self.exo} {self.code} ({self.kind})"

    @property
    def base(self) -> ThresholdSet:
        return ThresholdSet.default(self.exo)


@dataclass(frozen=True)
class Proposal:
    """One thing a clinician would be asked to sign, with its new-trial reports."""

    subject: Subject
    what: str
    verdict: Verdict
    new_before: AccuracyReport
    new_after: AccuracyReport


#: eWalk seed 0 SIM-008 (slow sit): eq. 5's W-S/S-W alone loses a new trial's stair transitions.
KNOWN_FAILURE = ("ewalk", "outlier", 8)


def simulate() -> tuple[list[Subject], Subject]:
    """The cohort, and the known-failure subject (simulated with the eWalk outliers)."""
    subjects = []
    known = None
    for exo, cohort, n, keep in COHORTS:
        base = ThresholdSet.default(exo)
        sims = simulate_cohort(
            n,
            seed=SEED,
            exo_model=exo,
            profile="outlier" if cohort == "outlier" else "typical",
            n_trials=N_PROTOCOL + N_NEW,
            light_seat=cohort == "light_seat",
        )
        for k in range(1, n + 1):
            if k not in keep and (exo, cohort, k) != KNOWN_FAILURE:
                continue
            params, trials = sims[k - 1]
            processed = [process_trial(s.trial, base) for s in trials]
            kind = params.outlier_kind or cohort
            subject = Subject(
                exo, params.code, kind, processed[:N_PROTOCOL], processed[N_PROTOCOL:]
            )
            if k in keep:
                subjects.append(subject)
            else:
                known = subject
    assert known is not None
    return subjects, known


def proposals_of(subject: Subject, method: str, run: MultiPairResult) -> list[Proposal]:
    """Each pair's result (against the set it started from) and, for several pairs, the set."""
    out = []
    start = subject.base
    for r in run.results:
        assert r.proof is not None
        out.append(
            Proposal(
                subject,
                f"{method} {r.pair.value}",
                r.proof,
                evaluate(subject.new, start),
                evaluate(subject.new, r.thresholds),
            )
        )
        if len(run.pairs) == 1 or r.proof.offered:  # tune_pairs chains only what is offered
            start = r.thresholds
    if len(run.pairs) > 1 and run.proof is not None:
        out.append(
            Proposal(
                subject,
                f"{method} set",
                run.proof,
                evaluate(subject.new, subject.base),
                evaluate(subject.new, run.thresholds),
            )
        )
    return out


@dataclass(frozen=True)
class Evidence:
    subjects: list[Subject]
    known: Subject  # the known failure, SBA only
    runs: dict[tuple[str, str], MultiPairResult]  # (subject name, method)
    gsa_affected: dict[str, TuningResult]  # GSA on the outliers' affected pair, from Table I
    proposals: list[Proposal]


@pytest.fixture(scope="module")
def evidence() -> Evidence:
    subjects, known = simulate()
    runs: dict[tuple[str, str], MultiPairResult] = {}
    gsa_affected: dict[str, TuningResult] = {}
    props: list[Proposal] = []
    with threadpool_limits(limits=1, user_api="blas"):  # the GP is tiny; threads only hurt
        for s in subjects:
            affected = AFFECTED.get(s.kind)
            for method in ("sba", "gsa", "bo"):
                pairs = [affected] if method == "bo" and affected else list(Pair)
                try:
                    run = tune_pairs(method, pairs, s.protocol, s.base)
                except TuningError:  # SBA: no estimate for any pair, nothing to propose
                    assert method == "sba"
                    continue
                runs[(s.name, method)] = run
                props += proposals_of(s, method, run)
            if affected:
                gsa_affected[s.name] = tune("gsa", affected, s.protocol, s.base)
    return Evidence(subjects, known, runs, gsa_affected, props)


def pair_accuracy(report: AccuracyReport, pair: Pair) -> float:
    counts = report.counts()
    a, b = (counts[t] for t in pair.transitions)
    return 100.0 * (a.correct + b.correct) / (a.total + b.total)


def harm(before: AccuracyReport, after: AccuracyReport) -> str:
    """What the acceptance forbids: a lost detection or more false switches per minute."""
    lost = lost_detections(before, after)
    more = after.false_switches_per_min > before.false_switches_per_min
    return (f"loses {lost} detection(s) " if lost else "") + ("adds false switches" if more else "")


def test_the_cohort_has_every_kind_a_light_seat_and_a_typical_subject(
    evidence: Evidence,
) -> None:
    kinds = {s.kind for s in evidence.subjects}
    assert kinds == {*OUTLIER_KINDS, "light_seat", "typical"}


def test_every_proposal_is_proven_on_the_evaluation_trials(evidence: Evidence) -> None:
    bases = {p.verdict.basis for p in evidence.proposals}
    assert bases == {"evaluation trials"}


def test_some_proposals_are_offered_and_some_refused(evidence: Evidence) -> None:
    offered = {p.verdict.offered for p in evidence.proposals}
    assert offered == {True, False}


@pytest.mark.parametrize("trials", ["proof", "new"])
def test_no_offered_proposal_loses_a_detection_or_adds_false_switches(
    evidence: Evidence, trials: str
) -> None:
    harmful = []
    for p in evidence.proposals:
        if not p.verdict.offered:
            continue
        if trials == "proof":
            why = harm(p.verdict.before, p.verdict.after)
        else:
            why = harm(p.new_before, p.new_after)
        if why:
            harmful.append(f"{p.subject.name} {p.what}: {why}")
    assert harmful == []


@pytest.mark.parametrize("method", ["bo", "gsa"])
def test_the_fixable_outliers_affected_pairs_are_lifted_as_offered(
    evidence: Evidence, method: str
) -> None:
    gains = []
    for s in evidence.subjects:
        if s.kind not in AFFECTED or s.kind == "misaligned":
            continue
        run = evidence.runs[(s.name, method)]
        offered = run.thresholds if run.proof is not None and run.proof.offered else s.base
        pair = AFFECTED[s.kind]
        before = pair_accuracy(evaluate(s.new, s.base), pair)
        gains.append(pair_accuracy(evaluate(s.new, offered), pair) - before)
    assert len(gains) == 3
    assert statistics.fmean(gains) >= 20.0, gains


def test_bo_proposes_within_5_percent_of_gsa_s_j(evidence: Evidence) -> None:
    """J where BO proposes against J where GSA proposes (robust centre and do-no-harm)."""
    ratios = {}
    for name, gsa in evidence.gsa_affected.items():
        (bo,) = evidence.runs[(name, "bo")].results
        assert gsa.best_j > 0
        ratios[name] = bo.best_j / gsa.best_j
    assert len(ratios) == 5
    assert [k for k, r in ratios.items() if r > 1.05] == []


@pytest.mark.xfail(
    strict=True,
    reason="known (docs/reproduction.md 6.5): BO's 30 samples miss the narrow basin of the "
    "strict J of eWalk SIM-003 (small_step_descent); the robust centre's fine grid finds it",
)
def test_bo_own_search_within_5_percent_of_the_grid_minimum(evidence: Evidence) -> None:
    name = next(s.name for s in evidence.subjects if s.kind == "small_step_descent")
    (bo,) = evidence.runs[(name, "bo")].results
    gsa = evidence.gsa_affected[name]
    ratio = min(row["j"] for row in bo.trace) / min(row["j"] for row in gsa.trace)
    assert ratio <= 1.05


@pytest.fixture(scope="module")
def known_sba(evidence: Evidence) -> list[Proposal]:
    """SBA on all pairs of the known-failure subject: its offered proposals."""
    s = evidence.known
    run = tune_pairs("sba", list(Pair), s.protocol, s.base)
    return [p for p in proposals_of(s, "sba", run) if p.verdict.offered]


def test_the_proof_offers_sba_for_the_slow_sit_subject(
    evidence: Evidence, known_sba: list[Proposal]
) -> None:
    assert evidence.known.kind == "slow_sit"
    assert len(known_sba) == 2  # the W-S/S-W result and the set holding it


def test_sba_offered_for_a_slow_sit_subject_does_no_harm_on_new_trials(
    known_sba: list[Proposal],
) -> None:
    """Eq. 5's S-W (-2.14 deg/s) keeps 6.6 deg/s from the subject's slower training stand-up
    (-8.71), less than a quarter of the gap up to Ω's border; SBA's margin step moves it to
    the gap's centre, which a new trial's near-still stand-up (-0.87 deg/s) still passes.
    Without the margin step (``sba_estimate(..., margin=False)`` in the engine) this fails:
    trial-07 loses its four stair transitions."""
    assert [harm(p.new_before, p.new_after) for p in known_sba] == ["", ""]
