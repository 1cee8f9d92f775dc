"""Issue 16, item 4 on a small cohort: with few labelled trials, proposals are proven by LOTO.

The full evidence is ``benchmarks/reproduce.py`` → ``docs/reproduction.md`` section 8 (seeds 0
and 1, both exoskeletons). Here, seed 0, eWalk: the first four outliers (one per kind) and one
typical subject, with only their first three protocol trials labelled, and five new trials
(6-10 of the same simulation) that neither the search nor the proof sees.

Each pair is tuned alone (``tune``, as ``exotune tune --pair …``) on the three trials, in turn,
an offered pair chained into the next. Trial 3, the evaluation split, holds one of the pair's
transitions, fewer than the proof needs, so ``proof="auto"`` must tune on all three and prove by
leave-one-trial-out. With two trials and all pairs (``tune_pairs``), no trial is left for
evaluation at all: GSA's set is cross-validated with one-trial folds, and SBA's has no proof
(eq. 5 cannot be fitted on one trial). BO tunes the outliers' affected pair only (each of its
leave-one-trial-out proofs runs BO four times).

These tests can fail: with ``N_PROOF_TRANSITIONS = 1`` in ``core/tuning/engine.py`` trial 3's
single transition would prove every pair on the evaluation split and the basis test fails; a
proposal that passes its folds but harms on the new trials fails the no-harm test.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import pytest
from threadpoolctl import threadpool_limits

from exotune.core.accuracy import AccuracyReport, lost_detections
from exotune.core.pipeline import ProcessedTrial, evaluate, process_trial
from exotune.core.sim import OUTLIER_KINDS, simulate_cohort
from exotune.core.tuning import TuningError, tune, tune_pairs
from exotune.core.types import Pair, ThresholdSet
from exotune.core.verdict import Verdict

EXO, SEED = "ewalk", 0
N_LABELLED, N_PROTOCOL, N_NEW = 3, 5, 5
LOTO = "leave-one-trial-out"
AFFECTED = {
    "low_stair_flexion": Pair.STAIR_ASCENT,
    "small_step_descent": Pair.STAIR_DESCENT,
    "slow_sit": Pair.SIT,
    "misaligned": Pair.STAIR_ASCENT,
}
BASE = ThresholdSet.default(EXO)


@dataclass(frozen=True)
class Subject:
    code: str
    kind: str
    labelled: list[ProcessedTrial]  # trials 1-3
    new: list[ProcessedTrial]  # trials 6-10


@dataclass(frozen=True)
class Proposal:
    subject: Subject
    what: str
    verdict: Verdict
    new_before: AccuracyReport
    new_after: AccuracyReport


def subjects() -> list[Subject]:
    out = []
    for profile, n in (("outlier", 4), ("typical", 1)):
        cohort = simulate_cohort(
            n, seed=SEED, exo_model=EXO, profile=profile, n_trials=N_PROTOCOL + N_NEW
        )
        for params, sims in cohort:
            trials = [process_trial(s.trial, BASE) for s in sims]
            out.append(
                Subject(
                    params.code,
                    params.outlier_kind or "typical",
                    trials[:N_LABELLED],
                    trials[N_PROTOCOL:],
                )
            )
    return out


@dataclass(frozen=True)
class Evidence:
    subjects: list[Subject]
    pairs: list[Proposal]  # 3 trials, one pair at a time
    sets: dict[tuple[str, str], Verdict | None]  # (code, method) → 2 trials, all pairs
    offered: dict[tuple[str, str], ThresholdSet]  # (code, method) → chain of offered pairs


@pytest.fixture(scope="module")
def evidence() -> Evidence:
    subs = subjects()
    pairs: list[Proposal] = []
    sets: dict[tuple[str, str], Verdict | None] = {}
    offered: dict[tuple[str, str], ThresholdSet] = {}
    with threadpool_limits(limits=1, user_api="blas"):
        for s in subs:
            for method in ("sba", "gsa", "bo"):
                affected = AFFECTED.get(s.kind)
                if method == "bo" and affected is None:
                    continue
                th = BASE
                for pair in [affected] if method == "bo" and affected else list(Pair):
                    try:
                        result = tune(method, pair, s.labelled, th)
                    except TuningError:  # SBA: no estimate for this pair
                        assert method == "sba"
                        continue
                    assert result.proof is not None
                    pairs.append(
                        Proposal(
                            s,
                            f"{method} {pair.value}",
                            result.proof,
                            evaluate(s.new, th),
                            evaluate(s.new, result.thresholds),
                        )
                    )
                    if result.proof.offered:
                        th = result.thresholds
                offered[(s.code, method)] = th
            for method in ("sba", "gsa"):
                try:
                    run = tune_pairs(method, list(Pair), s.labelled[:2], BASE)
                except TuningError:
                    sets[(s.code, method)] = None
                    continue
                sets[(s.code, method)] = run.proof
                if run.proof is not None:
                    pairs.append(
                        Proposal(
                            s,
                            f"{method} set (2 trials)",
                            run.proof,
                            evaluate(s.new, BASE),
                            evaluate(s.new, run.thresholds),
                        )
                    )
    return Evidence(subs, pairs, sets, offered)


def test_the_cohort_has_every_outlier_kind_and_a_typical_subject(evidence: Evidence) -> None:
    assert {s.kind for s in evidence.subjects} == {*OUTLIER_KINDS, "typical"}
    assert all(len(s.labelled) == N_LABELLED for s in evidence.subjects)


def test_every_pair_proposal_on_three_trials_is_proven_by_leave_one_trial_out(
    evidence: Evidence,
) -> None:
    singles = [p for p in evidence.pairs if "set" not in p.what]
    assert len(singles) >= 30
    assert {p.verdict.basis for p in singles} == {LOTO}
    # Three folds, each judging one trial with the proposal tuned on the other two.
    assert {len(p.verdict.trials) for p in singles} == {N_LABELLED}


def test_two_trials_all_pairs_gsa_is_cross_validated_and_sba_cannot_be(
    evidence: Evidence,
) -> None:
    for s in evidence.subjects:
        gsa = evidence.sets[(s.code, "gsa")]
        assert gsa is not None
        assert (gsa.basis, len(gsa.trials)) == (LOTO, 2)
        sba = evidence.sets[(s.code, "sba")]
        assert sba is None or (sba.basis, sba.offered) == ("none", False)


def test_some_proposals_are_offered_and_some_refused(evidence: Evidence) -> None:
    assert {p.verdict.offered for p in evidence.pairs} == {True, False}


def test_no_offered_proposal_loses_a_detection_or_adds_false_switches_on_new_trials(
    evidence: Evidence,
) -> None:
    harmful = []
    for p in evidence.pairs:
        if not p.verdict.offered:
            continue
        lost = lost_detections(p.new_before, p.new_after)
        more = p.new_after.false_switches_per_min > p.new_before.false_switches_per_min
        if lost or more:
            harmful.append(f"{p.subject.code} ({p.subject.kind}) {p.what}: lost {lost}, {more}")
    assert harmful == []


@pytest.mark.parametrize("method", ["bo", "gsa"])
def test_the_fixable_outliers_affected_pairs_are_lifted_on_new_trials(
    evidence: Evidence, method: str
) -> None:
    gains = []
    for s in evidence.subjects:
        pair = AFFECTED.get(s.kind)
        if pair is None or s.kind == "misaligned":
            continue
        before = evaluate(s.new, BASE).counts()
        after = evaluate(s.new, evidence.offered[(s.code, method)]).counts()
        gained = sum(after[t].correct - before[t].correct for t in pair.transitions)
        total = sum(before[t].total for t in pair.transitions)
        gains.append(100.0 * gained / total)
    assert len(gains) == 3
    assert statistics.fmean(gains) >= 20.0, gains
