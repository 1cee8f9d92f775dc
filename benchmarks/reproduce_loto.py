"""Issue 16 evidence, few trials: proposals proven by leave-one-trial-out, judged on new trials.

A subject with only a few labelled protocol trials (``reproduce.run_all`` takes them from the
cohorts of section 6: per seed and exoskeleton the first four outliers, one per kind, and the
first two typical subjects):

* **3 trials, one pair at a time** (:func:`few_trials_run`): ``tune(method, pair, trials 1-3)``
  for W-S/S-W, then W-SA/SA-W, then W-SD/SD-W, each from the set so far (an offered pair is
  chained, as a clinician running ``exotune tune --pair …`` three times and signing each
  offered one would). Trial 3, the evaluation split, holds one of the pair's transitions, fewer
  than the proof needs (``engine.N_PROOF_TRANSITIONS``), so ``proof="auto"`` tunes on all three
  trials and proves by leave-one-trial-out (three folds of two trials).
* **2 trials, all pairs** (``tune_pairs``, ``exotune tune --pair all``): no trial is left for
  evaluation, so the set is cross-validated with one-trial folds. SBA cannot be tuned on one
  trial (eq. 5 needs two transition cycles for a std), so its sets have no proof; BO is left
  out of this variant for run time (GSA, which it must come within 5 % of, stands in).

The new trials 6-10 of section 6 are seen by neither the search nor the proof.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from exotune.core.accuracy import AccuracyReport
from exotune.core.pipeline import ProcessedTrial, evaluate
from exotune.core.tuning import MultiPairResult, TuningError, tune, tune_pairs
from exotune.core.types import Pair, ThresholdSet
from exotune.core.verdict import Verdict
from reproduce_evidence import (
    GROUP_NAMES,
    GROUPS,
    METHOD_NAMES,
    WHY_NOT,
    harms,
    pair_acc,
    pct,
    pooled,
    why_not,
    wrong_pct,
)

N_THREE, N_TWO = 3, 2
FEW_OUTLIERS, FEW_TYPICAL = 4, 2
METHODS = ("sba", "bo", "gsa")
SET_METHODS = ("sba", "gsa")
LOTO = "leave-one-trial-out"
MIN_GAIN_POINTS = 20.0
AFFECTED = {
    "low_stair_flexion": Pair.STAIR_ASCENT,
    "small_step_descent": Pair.STAIR_DESCENT,
    "slow_sit": Pair.SIT,
    "misaligned": Pair.STAIR_ASCENT,
}


@dataclass(frozen=True)
class FewProposal:
    """One proposal of the few-trials cohort, and what it does on the new trials."""

    method: str
    level: str  # "pair" (3 trials, one pair) or "set" (2 trials, all pairs)
    pair: Pair | None
    verdict: Verdict
    new_before: AccuracyReport
    new_after: AccuracyReport


@dataclass
class FewRun:
    """One subject of the few-trials cohort."""

    exo: str
    seed: int
    code: str
    kind: str
    new_default: AccuracyReport  # the defaults on the new trials
    offered: dict[str, ThresholdSet]  # per method: the chain of offered pairs (3 trials)
    new_offered: dict[str, AccuracyReport]
    proposals: list[FewProposal]
    not_tunable: Counter[str]  # per method: pairs SBA could not estimate (3 trials)

    @property
    def label(self) -> str:
        return f"{self.code} ({GROUP_NAMES[self.kind]})"


def few_trials_run(
    exo: str,
    seed: int,
    code: str,
    kind: str,
    protocol: Sequence[ProcessedTrial],
    fresh: Sequence[ProcessedTrial],
    *,
    iterations: int,
    bo_seed: int,
) -> FewRun:
    """Tune the subject on its first 3 (one pair at a time) and 2 (all pairs) trials."""
    base = ThresholdSet.default(exo)
    three, two = list(protocol[:N_THREE]), list(protocol[:N_TWO])
    run = FewRun(exo, seed, code, kind, evaluate(fresh, base), {}, {}, [], Counter())
    for method in METHODS:
        th = base
        for pair in Pair:
            try:
                result = tune(method, pair, three, th, iterations=iterations, seed=bo_seed)
            except TuningError:  # SBA: no estimate, the pair is not tuned
                run.not_tunable[method] += 1
                continue
            assert result.proof is not None
            run.proposals.append(
                FewProposal(
                    method,
                    "pair",
                    pair,
                    result.proof,
                    evaluate(fresh, th),
                    evaluate(fresh, result.thresholds),
                )
            )
            if result.proof.offered:
                th = result.thresholds
        run.offered[method] = th
        run.new_offered[method] = evaluate(fresh, th)
    for method in SET_METHODS:
        multi = _set_run(method, two, base, iterations, bo_seed)
        if multi is not None and multi.proof is not None:
            run.proposals.append(
                FewProposal(
                    method,
                    "set",
                    None,
                    multi.proof,
                    run.new_default,
                    evaluate(fresh, multi.thresholds),
                )
            )
    return run


def _set_run(
    method: str, trials: list[ProcessedTrial], base: ThresholdSet, iterations: int, seed: int
) -> MultiPairResult | None:
    try:
        return tune_pairs(method, list(Pair), trials, base, iterations=iterations, seed=seed)
    except TuningError:
        return None


# --------------------------------------------------------------------------- report


def _groups(runs: Sequence[FewRun], exo: str) -> list[tuple[str, list[FewRun]]]:
    out = []
    for g in GROUPS:
        members = [r for r in runs if r.exo == exo and r.kind == g]
        if members:
            out.append((g, members))
    return out


def _metric(report: AccuracyReport, metric: str) -> float:
    if metric == "acc":
        return report.overall().accuracy
    if metric == "fs":
        return report.false_switches_per_min
    return wrong_pct(report)


def _feel_cells(before: AccuracyReport, afters: Sequence[AccuracyReport]) -> list[str]:
    cells = []
    for metric in ("acc", "fs", "wm"):
        b = _metric(before, metric)
        cells.append(pct(b))
        for after in afters:
            a = _metric(after, metric)
            worse = a < b - 1e-9 if metric == "acc" else a > b + 1e-9
            cells.append(f"**{pct(a)}**" if worse else pct(a))
    return cells


def _head(columns: Sequence[str]) -> str:
    return " | ".join(
        f"{metric}: default | " + " | ".join(columns)
        for metric in ("accuracy %", "false switches/min", "wrong mode %")
    )


def feel_new_table(runs: Sequence[FewRun]) -> list[str]:
    """The new trials, defaults vs each method's chain of offered pairs (3 trials)."""
    names = [METHOD_NAMES[m] for m in METHODS]
    lines = [f"| exo | group | subjects | {_head(names)} |", "|---" * 15 + "|"]
    for exo in ("ewalk", "autonomyo"):
        for g, members in _groups(runs, exo):
            before = pooled(r.new_default for r in members)
            afters = [pooled(r.new_offered[m] for r in members) for m in METHODS]
            cells = _feel_cells(before, afters)
            lines.append(f"| {exo} | {GROUP_NAMES[g]} | {len(members)} | {' | '.join(cells)} |")
    lines.append("")
    return lines


def feel_held_out_table(runs: Sequence[FewRun]) -> list[str]:
    """The proof's held-out trials, pooled over the offered pair proposals of each method."""
    lines = [
        "| exo | method | offered pair proposals | "
        + _head(["offered"]).replace("default", "before")
        + " |",
        "|---" * 9 + "|",
    ]
    for exo in ("ewalk", "autonomyo"):
        for method in METHODS:
            offered = [
                p
                for r in runs
                if r.exo == exo
                for p in r.proposals
                if p.method == method and p.level == "pair" and p.verdict.offered
            ]
            if not offered:
                lines.append(f"| {exo} | {METHOD_NAMES[method]} | 0 |" + " — |" * 6)
                continue
            before = pooled(p.verdict.before for p in offered)
            after = pooled(p.verdict.after for p in offered)
            cells = _feel_cells(before, [after])
            lines.append(
                f"| {exo} | {METHOD_NAMES[method]} | {len(offered)} | {' | '.join(cells)} |"
            )
    lines.append("")
    return lines


def offered_table(runs: Sequence[FewRun]) -> list[str]:
    """Offered / refused with the reasons, per method and variant, and the proof bases."""
    lines = [
        "| method | variant | proposals | proof basis | offered | not offered | "
        + " | ".join(WHY_NOT)
        + " | SBA not applicable |",
        "|---" * (7 + len(WHY_NOT)) + "|",
    ]
    for method in METHODS:
        for level, variant in (("pair", "3 trials, one pair"), ("set", "2 trials, all pairs")):
            if level == "set" and method not in SET_METHODS:
                continue
            mine = [p for r in runs for p in r.proposals if p.method == method and p.level == level]
            bases = Counter(p.verdict.basis for p in mine)
            reasons = Counter(k for p in mine for k in why_not(p.verdict))
            offered = sum(p.verdict.offered for p in mine)
            cells = [
                str(len(mine)),
                ", ".join(f"{b} {n}" for b, n in sorted(bases.items())) or "—",
                str(offered),
                str(len(mine) - offered),
                *(str(reasons.get(k, 0)) for k in WHY_NOT),
                str(sum(r.not_tunable[method] for r in runs)) if level == "pair" else "",
            ]
            lines.append(f"| {METHOD_NAMES[method]} | {variant} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def acceptance(runs: Sequence[FewRun]) -> tuple[list[str], dict[str, bool]]:
    """Proof basis, no harm on the new trials, and the fixable outliers' pairs lifted."""
    props = [p for r in runs for p in r.proposals]
    owner = {id(p): r for r in runs for p in r.proposals}
    not_loto = [p for p in props if p.level == "pair" and p.verdict.basis != LOTO]
    set_bases = Counter((p.method, p.verdict.basis) for p in props if p.level == "set")
    offered = [p for p in props if p.verdict.offered]
    bad = [(p, harms(p.new_before, p.new_after, where=True)) for p in offered]
    bad = [(p, h) for p, h in bad if h]
    gains = {
        m: [
            pair_acc(r.new_offered[m], AFFECTED[r.kind]) - pair_acc(r.new_default, AFFECTED[r.kind])
            for r in runs
            if r.kind in AFFECTED and r.kind != "misaligned"
        ]
        for m in METHODS
    }
    mean = {m: sum(g) / len(g) if g else math.nan for m, g in gains.items()}
    ok = {
        "few-trials proofs are leave-one-trial-out": not not_loto,
        "few-trials offered proposals do no harm on new trials": not bad,
        "few-trials affected pairs lifted ≥ 20 points (BO)": mean["bo"] >= MIN_GAIN_POINTS,
    }

    def who(p: FewProposal) -> str:
        r = owner[id(p)]
        what = p.pair.value if p.pair else "set of all pairs"
        return f"{r.exo} seed {r.seed} {r.label}, {METHOD_NAMES[p.method]} {what}"

    lines = [
        f"1. Every pair proposal (3 trials) is proven by leave-one-trial-out: {len(props)} "
        f"proposals, {len([p for p in props if p.level == 'pair'])} of them pair results, "
        f"{len(not_loto)} on another basis"
        + (": " + "; ".join(who(p) for p in not_loto) if not_loto else "")
        + f" — **{'PASS' if not not_loto else 'FAIL'}**. The {N_TWO}-trial sets' proof "
        "bases: "
        + (", ".join(f"{METHOD_NAMES[m]} {b} {k}" for (m, b), k in sorted(set_bases.items())))
        + ".",
        f"2. No offered proposal loses a detection or raises false switches per minute on the "
        f"new trials 6-10: {len(offered)} offered, "
        + (
            "none does — **PASS**."
            if not bad
            else f"{len(bad)} do — **FAIL**: "
            + "; ".join(f"{who(p)}: {', '.join(h)}" for p, h in bad)
            + "."
        ),
        "3. The fixable outliers' affected pairs, as offered (the chain of offered pairs, 3 "
        "trials), mean gain on the new trials, points: "
        + ", ".join(f"{METHOD_NAMES[m]} {mean[m]:+.1f}" for m in METHODS)
        + f" ({len(gains['bo'])} subjects) — "
        + f"**{'PASS' if ok['few-trials affected pairs lifted ≥ 20 points (BO)'] else 'FAIL'}**.",
    ]
    return lines, ok


def loto_section(runs: Sequence[FewRun], number: int = 8) -> tuple[list[str], dict[str, bool]]:
    """Section 8 of docs/reproduction.md: the few-trials cohort."""
    if not runs:
        return [], {}
    n = Counter((r.exo, r.kind) for r in runs)
    cohort = ", ".join(
        f"{exo} {GROUP_NAMES[g]} {n[(exo, g)]}"
        for exo in ("ewalk", "autonomyo")
        for g in GROUPS
        if n[(exo, g)]
    )
    seeds = ", ".join(str(s) for s in sorted({r.seed for r in runs}))
    a, ok = acceptance(runs)
    lines = [
        f"## {number}. Few trials: proposals proven by leave-one-trial-out (issue 16, item 4)",
        "",
        f"- **Cohort**: seeds {seeds}, both exoskeletons; per seed and exoskeleton the first "
        f"{FEW_OUTLIERS} outliers of section 6 (one per kind) and its first {FEW_TYPICAL} "
        f"typical subjects, with only their first {N_THREE} (or {N_TWO}) protocol trials "
        f"labelled. Subjects per group, seeds pooled: {cohort}.",
        f"- **3 trials, one pair at a time**: `tune(method, pair, trials 1-{N_THREE})` "
        "(`exotune tune --pair …`) for W-S/S-W, W-SA/SA-W, W-SD/SD-W in turn, each from the "
        "set so far; an offered pair is chained (as a clinician signing each offered one). "
        "Trial 3, the evaluation split, holds one of the pair's transitions, fewer than the "
        'proof needs (2), so `proof="auto"` tunes on all three trials and proves by '
        "leave-one-trial-out (each trial judged with the proposal of the same method run on "
        "the other two). *As offered*: the chain's final set.",
        f"- **{N_TWO} trials, all pairs** (`tune_pairs`, `exotune tune --pair all`): no trial "
        "is left for evaluation, so the set is cross-validated with one-trial folds. SBA "
        "cannot be tuned on one trial (eq. 5 needs two transition cycles), so its sets have "
        "no proof and are not offered; BO is left out of this variant for run time.",
        "- **New trials**: trials 6-10 of section 6, seen by neither the search nor the proof.",
        "",
        f"### {number}.1 What the user feels on the new trials, as offered",
        "",
        "Pooled over the group's subjects; bold: worse than the defaults.",
        "",
        *feel_new_table(runs),
        f"### {number}.2 On the proof's held-out trials",
        "",
        "Each offered pair proposal's leave-one-trial-out report (every trial judged with the "
        "proposal of the fold that left it out), pooled: before = the set the pair started "
        "from.",
        "",
        *feel_held_out_table(runs),
        f"### {number}.3 Offered or not, and why",
        "",
        *offered_table(runs),
        f"### {number}.4 Acceptance",
        "",
        *a,
        "",
    ]
    return lines, ok
