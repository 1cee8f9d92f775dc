"""Issue 16 evidence for ``benchmarks/reproduce.py``: what offered proposals do on unseen trials.

The measurements (run per subject by ``reproduce.run_subject``):

* :func:`edge_and_centre` — the search's own best point against the robust centre the
  proposal moved to (``exotune.core.tuning.robust``), their margins, and what each does on
  the proof's unseen trials and on new trials;
* :func:`mapping_run` — the misalignment mapping (fitted by leave-one-trial-out, and the
  paper's Table II preset) judged as ``exotune map fit`` / ``map apply`` judge it.

The report sections (:func:`evidence_sections`) read those and the subjects' tuning chains.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from exotune.core.accuracy import AccuracyReport, lost_detections
from exotune.core.events import EventKind
from exotune.core.misalignment import (
    PAPER_TABLE_II,
    MisalignmentError,
    MisalignmentWeights,
    reference_cycle,
)
from exotune.core.misalignment.proof import (
    cross_validate_fit,
    fit_on_trials,
    judge_weights,
    mapped_trial,
)
from exotune.core.pipeline import ProcessedTrial, evaluate, process_trial
from exotune.core.trial import Trial
from exotune.core.tuning import Objective, TuningResult, grid_search
from exotune.core.tuning.robust import (
    ABS_TOLERANCE,
    FINE_STEP,
    REL_TOLERANCE,
    j_surface,
    robust_point,
)
from exotune.core.types import Mode, Pair, ThresholdSet
from exotune.core.verdict import Verdict, judge

if TYPE_CHECKING:
    from reproduce import SubjectRun

Point = tuple[float, float]
#: Subject groups of the issue-16 cohorts, in report order.
GROUPS = (
    "typical",
    "low_stair_flexion",
    "small_step_descent",
    "slow_sit",
    "misaligned",
    "light_seat",
)
GROUP_NAMES = {g: g.replace("_", " ") for g in GROUPS}
#: Chains whose proposals the acceptance covers: the default objective, both protocols.
DEFAULT_CHAINS = tuple((v, m) for v in ("paper", "all") for m in ("sba", "bo", "gsa"))
METHOD_NAMES = {"sba": "SBA", "bo": "BO", "gsa": "GSA"}
#: Why a proposal is not offered, in report order (a verdict can have several regressions).
WHY_NOT = (
    "loses a detection",
    "adds false switches",
    "adds wrong-mode time",
    "changes nothing",
    "no change",
    "no unseen trial",
)
MIN_GAIN_POINTS = 20.0
J_TOLERANCE = 0.05
MIN_J_SHARE = 0.8


# --------------------------------------------------------------------------- measurements


@dataclass(frozen=True)
class EdgeCentre:
    """One BO or GSA step: the search's best point against the robust centre.

    ``kind``: ``"centre"`` (the proposal is the centre, away from the search's point),
    ``"kept"`` (the centre is the search's point), ``"do-no-harm"`` (the proposal is
    neither: the do-no-harm rule chose another point or kept the current thresholds).
    """

    method: str
    pair: Pair
    search: Point
    search_j: float
    centre: Point
    centre_j: float
    proposal: Point
    search_margin: float
    centre_margin: float
    near_share: float  # share of Ω's fine grid within 1 % of J's minimum
    kind: str
    proof: dict[str, Verdict]  # "search" / "centre" / "proposal" on the proof's unseen trials
    new: dict[str, Verdict]  # the same on the new trials

    @property
    def moved(self) -> bool:
        return self.kind != "kept"


def _memo(objective: Objective) -> Callable[[Point], float]:
    cache: dict[Point, float] = {}

    def j(point: Point) -> float:
        key = (round(float(point[0]), 9), round(float(point[1]), 9))
        if key not in cache:
            cache[key] = float(objective(key))
        return cache[key]

    return j


def _margins(surface: np.ndarray, step: float, reference: float) -> np.ndarray:
    """Distance of each fine-grid point to J's near-optimal edge (0 outside), as robust.py."""
    near = surface <= reference + REL_TOLERANCE * abs(reference) + ABS_TOLERANCE
    padded = np.pad(near, 1, constant_values=False)
    distance = ndimage.distance_transform_edt(padded, sampling=step)[1:-1, 1:-1]
    return np.where(near, np.maximum(0.0, distance - step / 2), 0.0)


def _nearest(axis: np.ndarray, value: float) -> int:
    return int(np.argmin(np.abs(axis - value)))


def search_point(result: TuningResult, j: Callable[[Point], float], current: Point) -> Point:
    """The point the search itself chose: BO's earliest lowest-J sample, GSA's grid pick."""
    if result.method == "gsa":
        return grid_search(j, result.pair, current).best
    best = min(result.trace, key=lambda row: row["j"])  # min keeps the earliest of ties
    x, y = best["thresholds"]
    return (float(x), float(y))


def with_pair(base: ThresholdSet, pair: Pair, point: Point) -> ThresholdSet:
    go, back = pair.transitions
    return base.with_values({go: point[0], back: point[1]})


def verdict_of(
    trials: Sequence[ProcessedTrial], base: ThresholdSet, after: ThresholdSet
) -> Verdict:
    """What ``after`` does against ``base`` on ``trials``, judged as tune's proof judges."""
    return judge(
        evaluate(trials, base),
        evaluate(trials, after),
        basis="evaluation trials",
        trials=tuple(p.trial.name or "?" for p in trials),
        changed=after.as_dict() != base.as_dict(),
    )


def edge_and_centre(
    result: TuningResult,
    base: ThresholdSet,
    train: Sequence[ProcessedTrial],
    evaluation: Sequence[ProcessedTrial],
    fresh: Sequence[ProcessedTrial],
) -> EdgeCentre:
    """Rebuild the step's J, find the search's own point and the centre, judge both."""
    pair = result.pair
    go, back = pair.transitions
    current = (base[go], base[back])
    j = _memo(Objective(train, pair, base, variant=result.objective))
    search = search_point(result, j, current)
    search_j = j(search)
    choice = robust_point(j, pair, search, search_j)
    axis, surface = j_surface(j, pair)  # memoized: robust_point evaluated the same grid
    margins = _margins(surface, FINE_STEP[pair], min(search_j, float(np.min(surface))))

    def margin(point: Point) -> float:
        return float(margins[_nearest(axis, point[1]), _nearest(axis, point[0])])

    proposal = result.pair_values
    if not choice.moved:
        kind = "kept" if np.allclose(proposal, search) else "do-no-harm"
    else:
        kind = "centre" if np.allclose(proposal, choice.point) else "do-no-harm"
    points = {"search": search, "centre": choice.point, "proposal": proposal}
    return EdgeCentre(
        method=result.method,
        pair=pair,
        search=search,
        search_j=search_j,
        centre=choice.point,
        centre_j=choice.j,
        proposal=proposal,
        search_margin=margin(search),
        near_share=float(np.mean(margins > 0) if margins.size else 0.0),
        centre_margin=choice.margin,
        kind=kind,
        proof={
            k: verdict_of(evaluation, base, with_pair(base, pair, p)) for k, p in points.items()
        },
        new={k: verdict_of(fresh, base, with_pair(base, pair, p)) for k, p in points.items()},
    )


@dataclass(frozen=True)
class MappingRun:
    """The misalignment mapping on one subject, judged with the default thresholds.

    ``fitted``: weights fitted on the stair-ascent cycles (Bovi reference, as ``exotune map
    fit`` does by default), judged by leave-one-trial-out on trials 1-5; ``fitted_new``: the
    weights fitted on trials 1-5, judged on the new trials; ``preset`` / ``preset_new``: the
    paper's Table II weights on trials 1-5 / on the new trials. None: the weights do not
    fit those trials (``errors`` says why).
    """

    fitted: Verdict | None
    fitted_new: Verdict | None
    preset: Verdict | None
    preset_new: Verdict | None
    errors: tuple[str, ...]
    fitted_weights: tuple[float, ...] | None = None  # fitted on trials 1-5
    #: THR-band entries (THR_UP events) on trials 1-5: measured, fitted mapping, preset.
    band_entries: tuple[int, int, int] | None = None


def mapping_run(protocol: Sequence[Trial], new: Sequence[Trial], exo: str) -> MappingRun:
    """Judge the fitted mapping and the Table II preset as ``exotune map fit/apply`` do."""
    thresholds = ThresholdSet.default(exo)
    reference = reference_cycle("stair_ascent")
    errors: list[str] = []

    def attempt(what: str, make: Callable[[], Verdict]) -> Verdict | None:
        try:
            return make()
        except MisalignmentError as exc:
            errors.append(f"{what}: {exc}")
            return None

    fitted = attempt(
        "fitted",
        lambda: cross_validate_fit(protocol, Mode.STAIR_ASCENT, reference, thresholds),
    )

    weights: list[MisalignmentWeights] = []

    def fitted_on_new() -> Verdict:
        fit, _ = fit_on_trials(protocol, Mode.STAIR_ASCENT, reference)
        weights.append(fit.weights)
        return judge_weights(new, fit.weights, thresholds)

    fitted_new = attempt("fitted, new trials", fitted_on_new)
    entries = None
    if weights:
        try:
            entries = (
                _band_entries(protocol, thresholds),
                _band_entries(
                    [mapped_trial(t, weights[0]) for t in protocol],
                    thresholds,
                ),
                _band_entries([mapped_trial(t, PAPER_TABLE_II) for t in protocol], thresholds),
            )
        except MisalignmentError as exc:
            errors.append(f"band entries: {exc}")
    return MappingRun(
        fitted=fitted,
        fitted_new=fitted_new,
        preset=attempt("preset", lambda: judge_weights(protocol, PAPER_TABLE_II, thresholds)),
        preset_new=attempt(
            "preset, new trials", lambda: judge_weights(new, PAPER_TABLE_II, thresholds)
        ),
        errors=tuple(errors),
        fitted_weights=tuple(float(x) for x in weights[0].vector) if weights else None,
        band_entries=entries,
    )


def _band_entries(trials: Sequence[Trial], thresholds: ThresholdSet) -> int:
    """How often the thigh enters the THR band from below (THR_UP events)."""
    total = 0
    for trial in trials:
        events = process_trial(trial, thresholds).events
        total += int(np.count_nonzero(events.of_kind(EventKind.THR_UP)))
    return total


# --------------------------------------------------------------------------- numbers


def pooled(reports: Iterable[AccuracyReport]) -> AccuracyReport:
    return AccuracyReport(tuple(t for r in reports for t in r.trials))


def wrong_pct(report: AccuracyReport) -> float:
    return 100.0 * report.wrong_mode_s / report.labelled_s if report.labelled_s else math.nan


def lost_where(before: AccuracyReport, after: AccuracyReport) -> str:
    """Which detections are lost, trial by trial: ``"trial-07: W-SA, SA-W"``."""
    parts = []
    for tb, ta in zip(before.trials, after.trials, strict=True):
        lost = [
            db.transition.value
            for db, da in zip(tb.detections, ta.detections, strict=True)
            if db.detected and not da.detected
        ]
        if lost:
            parts.append(f"{tb.name.rsplit('/', 1)[-1]}: {', '.join(lost)}")
    return "; ".join(parts)


def harms(before: AccuracyReport, after: AccuracyReport, *, where: bool = False) -> list[str]:
    """What the acceptance forbids: a lost detection, more false switches per minute."""
    out = []
    lost = lost_detections(before, after)
    if lost:
        out.append(
            f"loses {lost} detection(s)" + (f" ({lost_where(before, after)})" if where else "")
        )
    if after.false_switches_per_min > before.false_switches_per_min + 1e-12:
        out.append(
            f"false switches {before.false_switches_per_min:.2f} → "
            f"{after.false_switches_per_min:.2f}/min"
        )
    return out


def why_not(verdict: Verdict) -> list[str]:
    """The kinds of reason a verdict does not offer its proposal (empty when offered)."""
    if verdict.offered:
        return []
    if not verdict.changed:
        return ["no change"]
    if verdict.basis == "none":
        return ["no unseen trial"]
    kinds = set()
    for phrase in verdict.regressions:
        if phrase.startswith("loses"):
            kinds.add("loses a detection")
        elif "false switch" in phrase:
            kinds.add("adds false switches")
        elif "wrong mode" in phrase:
            kinds.add("adds wrong-mode time")
    return [k for k in WHY_NOT if k in kinds] or ["changes nothing"]


def short(verdict: Verdict | None) -> str:
    if verdict is None:
        return "—"
    return "offered" if verdict.offered else "not offered (" + ", ".join(why_not(verdict)) + ")"


def arrow(a: float, b: float, fmt: str = "{:.1f}", worse_if_higher: bool = True) -> str:
    if math.isnan(a) or math.isnan(b):
        return "—"
    text = f"{fmt.format(a)} → {fmt.format(b)}"
    worse = b > a + 1e-9 if worse_if_higher else b < a - 1e-9
    return f"**{text}**" if worse else text


def pct(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.1f}"


def pair_acc(report: AccuracyReport, pair: Pair) -> float:
    counts = report.counts()
    a, b = (counts[t] for t in pair.transitions)
    total = a.total + b.total
    return 100.0 * (a.correct + b.correct) / total if total else math.nan


def search_min_j(result: TuningResult) -> float:
    """The lowest J the search itself evaluated (BO's samples, GSA's grid)."""
    return min(float(row["j"]) for row in result.trace)


def j_ratio(bo: TuningResult, gsa: TuningResult) -> float:
    """BO's lowest sampled J over GSA's grid minimum (the searches' own minima)."""
    b, g = search_min_j(bo), search_min_j(gsa)
    if g > 0:
        return b / g
    return 1.0 if b <= g else math.inf


# --------------------------------------------------------------------------- proposals


@dataclass(frozen=True)
class Proposal:
    """One proposal a clinician would see: a pair's result or a multi-pair set."""

    run: SubjectRun
    chain: tuple[str, str]  # (variant, method)
    level: str  # "pair" or "set"
    pair: Pair | None
    verdict: Verdict
    new_before: AccuracyReport
    new_after: AccuracyReport

    @property
    def where(self) -> str:
        variant, method = self.chain
        what = (
            self.pair.value
            if self.pair
            else "set of " + ", ".join(p.value for p in self.run.chains[self.chain].steps)
        )
        protocol = "all pairs" if variant == "all" else "paper protocol"
        return f"{METHOD_NAMES[method]} ({protocol}), {what}"


def proposals(runs: Sequence[SubjectRun], chains: Sequence[tuple[str, str]]) -> list[Proposal]:
    """Every proposal of these chains: each pair's result, and each set of several pairs."""
    out = []
    for run in runs:
        for key in chains:
            chain = run.chains[key]
            for pair, step in chain.steps.items():
                if isinstance(step, TuningResult) and step.proof is not None:
                    nb, na = chain.pair_new[pair]
                    out.append(Proposal(run, key, "pair", pair, step.proof, nb, na))
            if len(chain.steps) > 1 and chain.proof is not None:
                out.append(
                    Proposal(run, key, "set", None, chain.proof, run.default_new, chain.fresh)
                )
    return out


# --------------------------------------------------------------------------- sections


def _groups(runs: Sequence[SubjectRun], exo: str) -> list[tuple[str, list[SubjectRun]]]:
    out = []
    for g in GROUPS:
        members = [r for r in runs if r.exo == exo and r.kind == g]
        if members:
            out.append((g, members))
    return out


def feel_table(runs: Sequence[SubjectRun], trials: str) -> list[str]:
    """Accuracy, false switches/min, wrong-mode % per group: default vs each method as offered."""
    methods = ("sba", "bo", "gsa")
    head = " | ".join(
        f"{metric}: default | " + " | ".join(METHOD_NAMES[m] for m in methods)
        for metric in ("accuracy %", "false switches/min", "wrong mode %")
    )
    lines = [
        f"| exo | group | subjects | {head} |",
        "|---" * (3 + 3 * (1 + len(methods))) + "|",
    ]

    def report(r: SubjectRun, method: str | None) -> AccuracyReport:
        if method is None:
            return r.default if trials == "proof" else r.default_new
        chain = r.chains[("all", method)]
        return chain.offered_report if trials == "proof" else chain.fresh_offered

    for exo in sorted({r.exo for r in runs}, key=["ewalk", "autonomyo"].index):
        for g, members in _groups(runs, exo):
            before = pooled(report(r, None) for r in members)
            cells = []
            for metric in ("acc", "fs", "wm"):
                b = _metric(before, metric)
                cells.append(pct(b))
                for m in methods:
                    a = _metric(pooled(report(r, m) for r in members), metric)
                    worse = a < b - 1e-9 if metric == "acc" else a > b + 1e-9
                    cells.append(f"**{pct(a)}**" if worse else pct(a))
            lines.append(
                f"| {exo} | {GROUP_NAMES[g]} | {len(members)} | " + " | ".join(cells) + " |"
            )
    lines.append("")
    return lines


def _metric(report: AccuracyReport, metric: str) -> float:
    if metric == "acc":
        return report.overall().accuracy
    if metric == "fs":
        return report.false_switches_per_min
    return wrong_pct(report)


def offered_table(props: Sequence[Proposal], skipped: Counter[str]) -> list[str]:
    """Offered vs not offered, with the reasons counted by kind, per method and level."""
    lines = [
        "| method | level | proposals | offered | not offered | "
        + " | ".join(WHY_NOT)
        + " | SBA not applicable |",
        "|---" * (6 + len(WHY_NOT)) + "|",
    ]
    for method in ("sba", "bo", "gsa"):
        for level in ("pair", "set"):
            mine = [p for p in props if p.chain[1] == method and p.level == level]
            reasons = Counter(k for p in mine for k in why_not(p.verdict))
            offered = sum(p.verdict.offered for p in mine)
            cells = [str(len(mine)), str(offered), str(len(mine) - offered)]
            cells += [str(reasons.get(k, 0)) for k in WHY_NOT]
            cells.append(str(skipped.get(method, 0)) if level == "pair" else "")
            lines.append(f"| {METHOD_NAMES[method]} | {level} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def offered_by_group(props: Sequence[Proposal], runs: Sequence[SubjectRun]) -> list[str]:
    lines = [
        "| group | subjects | "
        + " | ".join(
            f"{METHOD_NAMES[m]}: pairs offered | sets offered" for m in ("sba", "bo", "gsa")
        )
        + " |",
        "|---" * 8 + "|",
    ]
    for g in GROUPS:
        members = {id(r) for r in runs if r.kind == g}
        if not members:
            continue
        cells = []
        for m in ("sba", "bo", "gsa"):
            for level in ("pair", "set"):
                mine = [
                    p
                    for p in props
                    if id(p.run) in members and p.chain[1] == m and p.level == level
                ]
                cells.append(f"{sum(p.verdict.offered for p in mine)} / {len(mine)}")
        lines.append(f"| {GROUP_NAMES[g]} | {len(members)} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def refused_harm_table(props: Sequence[Proposal]) -> list[str]:
    """Proposals not offered because they regress: where, how, and on the new trials."""
    rows = []
    for p in props:
        if p.verdict.offered or not p.verdict.regressions:
            continue
        new = harms(p.new_before, p.new_after)
        rows.append(
            f"| {p.run.exo} | {p.run.seed} | {p.run.label} | {p.where} | "
            f"{'; '.join(p.verdict.regressions)} | {'; '.join(new) or 'none'} |"
        )
    if not rows:
        return ["No proposal was refused for a regression.", ""]
    return [
        "| exo | seed | subject | proposal | regressions on the proof's unseen trials "
        "(why not offered) | on the new trials, had it been signed |",
        "|---" * 6 + "|",
        *rows,
        "",
    ]


def acceptance_offered(props: Sequence[Proposal]) -> tuple[list[str], bool, bool]:
    """A1: no offered proposal loses a detection or adds false switches/min, on either set."""
    offered = [p for p in props if p.verdict.offered]
    bad_proof = [(p, harms(p.verdict.before, p.verdict.after)) for p in offered]
    bad_proof = [(p, h) for p, h in bad_proof if h]
    bad_new = [(p, harms(p.new_before, p.new_after, where=True)) for p in offered]
    bad_new = [(p, h) for p, h in bad_new if h]
    subjects = {(p.run.exo, p.run.seed, p.run.kind, p.run.code) for p in offered}
    lines = [
        f"  - {len(offered)} offered proposals ({sum(p.level == 'pair' for p in offered)} "
        f"pair results, {sum(p.level == 'set' for p in offered)} multi-pair sets) of "
        f"{len(subjects)} subjects.",
        "  - On the proof's unseen trials (3-5): "
        + (
            "none loses a detection or raises false switches per minute — **PASS** (this "
            "holds by construction: the verdict offers nothing that regresses there)."
            if not bad_proof
            else f"{len(bad_proof)} do — **FAIL**: "
            + "; ".join(
                f"{p.run.exo} {p.run.seed} {p.run.label} {p.where}: {', '.join(h)}"
                for p, h in bad_proof
            )
            + "."
        ),
        "  - On the new trials (6-10, seen by neither the search nor the proof): "
        + (
            "none loses a detection or raises false switches per minute — **PASS**."
            if not bad_new
            else f"{len(bad_new)} of {len(offered)} do — **FAIL**: "
            + "; ".join(
                f"{p.run.exo} seed {p.run.seed} {p.run.label}, {p.where}: {', '.join(h)}"
                for p, h in bad_new
            )
            + "."
        ),
    ]
    if bad_new:
        lines.append("    " + _why_new_harm([p for p, _ in bad_new]))
    lines.append(
        "  - Before SBA's margin step (`core/tuning/sba_margin.py`; this script's run of "
        "2026-12-24 without it): 6 of 231 offered proposals harmed on the new trials, all "
        "SBA's W-S/S-W of two slow-sit subjects (ewalk seed 0 SIM-008, autonomyo seed 1 "
        "SIM-002), each counted as a pair result in both protocols and in its all-pairs set: "
        "eq. 5's S-W (-2.14, -0.84 deg/s) lay inside the spread of the subject's own "
        "stand-up speeds, and one new trial's near-still stand-up (-0.87, -0.76 deg/s) left "
        "the FSM in sit, missing that trial's four stair transitions. The step moves both "
        "to the centre of the gap between the subject's training stand-ups and Ω's border "
        "(docs/architecture.md 2.5)."
    )
    return lines, not bad_proof, not bad_new


def _why_new_harm(bad: Sequence[Proposal]) -> str:
    """The mechanism behind offered proposals that harm on the new trials, where it is one."""
    sit = [p for p in bad if p.chain[1] == "sba" and (p.pair in (Pair.SIT, None))]
    if len(sit) < len(bad):
        return "Not all of them share one cause; the per-trial losses above say where each happens."
    s_w = sorted(
        {
            round(step.pair_values[1], 2)
            for p in sit
            if isinstance(step := p.run.chains[p.chain].steps.get(Pair.SIT), TuningResult)
        }
    )
    subjects = sorted({f"{p.run.exo} seed {p.run.seed} {p.run.code}" for p in sit})
    stairs = {"W-SA", "SA-W", "W-SD", "SD-W"}
    one_trial_stairs = all(
        len(where := lost_where(p.new_before, p.new_after).split("; ")) == 1
        and set(where[0].split(": ")[1].split(", ")) <= stairs
        for p in sit
    )
    if not one_trial_stairs:
        return (
            f"All of them are SBA's W-S/S-W of slow-sit subjects ({', '.join(subjects)}); "
            "the per-trial losses above say where each happens."
        )
    return (
        f"Why: every one is SBA's W-S/S-W of a slow-sit subject ({', '.join(subjects)}), "
        "the same proposal counted as a pair result and in its set. SBA puts S-W at "
        f"{', '.join(f'{v:g}' for v in s_w)} deg/s (after its margin step), inside the spread "
        "of each subject's stand-up speeds through the THR band on the new trials. On one "
        "new trial the stand-up crosses the band more "
        "slowly than S-W: the FSM stays in sit and misses that trial's four stair "
        "transitions (the losses listed). The proof's three trials held no such stand-up. "
        "The same proposals gain W-S and S-W on the other new trials, so the accuracy "
        "tables of 6.1 still rise; the acceptance counts the loss, as it should."
    )


def lifted(runs: Sequence[SubjectRun]) -> tuple[list[str], bool]:
    """A2: the outliers' affected pairs, as offered (all pairs tuned), default → after."""
    lines = []
    ok = True
    for exo in ("ewalk", "autonomyo"):
        for seed in sorted({r.seed for r in runs}):
            group = [r for r in runs if r.exo == exo and r.seed == seed and r.affected]
            if not group:
                continue
            cells = []
            for method in ("sba", "bo", "gsa"):
                gains = []
                for r in group:
                    assert r.affected is not None
                    chain = r.chains[("all", method)]
                    before = pair_acc(r.default, r.affected)
                    gains.append(pair_acc(chain.offered_report, r.affected) - before)
                mean = statistics.fmean(gains)
                fixable = [g for g, r in zip(gains, group, strict=True) if r.kind != "misaligned"]
                cells.append(
                    f"{METHOD_NAMES[method]} {mean:+.1f} (without misaligned "
                    f"{statistics.fmean(fixable):+.1f})"
                )
                if method == "bo":
                    ok_here = mean >= MIN_GAIN_POINTS
                    ok = ok and ok_here
            new_gain = statistics.fmean(
                pair_acc(r.chains[("all", "bo")].fresh_offered, r.affected)  # type: ignore[arg-type]
                - pair_acc(r.default_new, r.affected)  # type: ignore[arg-type]
                for r in group
            )
            lines.append(
                f"     - {exo}, seed {seed} ({len(group)} outliers): mean gain of the affected "
                "pair on the proof's unseen trials, points: "
                + "; ".join(cells)
                + f"; BO on the new trials {new_gain:+.1f} — "
                + ("**PASS**" if ok_here else "**FAIL**")
            )
    return lines, ok


def bo_vs_gsa(runs: Sequence[SubjectRun]) -> tuple[list[str], bool, bool]:
    """A3: BO's J within 5 % of the GSA grid minimum, same starting set.

    Two readings: the proposals (``TuningResult.best_j`` of BO against GSA's: J where each
    proposes, after the robust centre, whose fine grid can find a basin BO's samples
    missed, and the do-no-harm rule) and BO's own search (its lowest sample against the
    grid minimum). Returns ``(lines, proposal ok, search ok)``.
    """
    lines = []
    ok_prop = ok_search = True
    for exo in ("ewalk", "autonomyo"):
        for seed in sorted({r.seed for r in runs}):
            mine = [r for r in runs if r.exo == exo and r.seed == seed]
            affected: list[tuple[SubjectRun, float, float]] = []
            steps: list[tuple[float, float]] = []
            for r in mine:
                chain = r.chains[("all", "bo")]
                for pair, step in chain.steps.items():
                    if not isinstance(step, TuningResult):
                        continue
                    gsa = chain.gsa_same_base[pair]
                    ratios = (_ratio(step.best_j, gsa.best_j), j_ratio(step, gsa))
                    steps.append(ratios)
                    if r.affected is pair:
                        affected.append((r, *ratios))
            if not affected:
                continue
            within = [sum(x[k] <= 1 + J_TOLERANCE for x in steps) for k in (0, 1)]
            within_aff = [sum(x[k + 1] <= 1 + J_TOLERANCE for x in affected) for k in (0, 1)]
            shares = [w / len(affected) for w in within_aff]
            ok_prop = ok_prop and shares[0] >= MIN_J_SHARE
            ok_search = ok_search and shares[1] >= MIN_J_SHARE
            missed = [f"{r.label} {s:.2f}{_near(r)}" for r, _, s in affected if s > 1 + J_TOLERANCE]
            lines.append(
                f"     - {exo}, seed {seed}: the proposals {within_aff[0]} of {len(affected)} "
                f"affected pairs ({within[0]} of {len(steps)} pair steps) — "
                + ("**PASS**" if shares[0] >= MIN_J_SHARE else "**FAIL**")
                + f"; BO's own search {within_aff[1]} of {len(affected)} ({within[1]} of "
                f"{len(steps)})"
                + (
                    f", not within (lowest sample / grid minimum): {', '.join(missed)}"
                    if missed
                    else ""
                )
                + " — "
                + ("**PASS**" if shares[1] >= MIN_J_SHARE else "**FAIL**")
            )
    if not ok_search or any("not within" in line for line in lines):
        lines.append(
            "     - Where BO's own search misses, the strict J's near-optimal region (within "
            "1 % of its minimum) covers a few per cent of Ω or less (in brackets) and J is "
            "nearly flat around it, so the GP has little to follow and 30 samples need luck "
            "to land in it. The proposal is at the minimum all the same because the robust step "
            "evaluates J on the whole fine grid: for those subjects, exotune's BO proposal is "
            "in effect a fine grid search. With the guarded J (no switch cost) BO's own "
            "search finds the small-step-descent basin (section 4, guarded-J rows)."
        )
    return lines, ok_prop, ok_search


def _near(run: SubjectRun) -> str:
    """How small the strict J's near-optimal region of the affected pair is (BO's step)."""
    share = [e.near_share for e in run.edges if e.method == "bo" and e.pair is run.affected]
    return f" (near-optimal region {100 * share[0]:.1f} % of Ω)" if share else ""


def _ratio(b: float, g: float) -> float:
    if g > 0:
        return b / g
    return 1.0 if b <= g else math.inf


POINTS = ("search", "centre", "proposal")


def _outcome(e: EdgeCentre, which: str) -> tuple[bool, bool, bool]:
    """(offered on trials 3-5, regresses there, regresses on the new trials)."""
    return (
        e.proof[which].offered,
        bool(e.proof[which].regressions),
        bool(e.new[which].regressions),
    )


def edge_centre_table(runs: Sequence[SubjectRun]) -> list[str]:
    """Per method: how often each point is offered, regresses, and is trusted wrongly."""
    lines = [
        "| method | steps | proposal = centre | do-no-harm choice | median margin: search's "
        "point → centre | offered on trials 3-5 | regresses on trials 3-5 | regresses on the "
        "new trials | offered on 3-5 yet regresses on the new trials |",
        "|---" * 9 + "|",
    ]
    for method in ("bo", "gsa"):
        steps = [e for r in runs for e in r.edges if e.method == method]
        if not steps:
            continue

        def counts(k: int, steps: list[EdgeCentre] = steps) -> str:
            return " / ".join(str(sum(_outcome(e, w)[k] for e in steps)) for w in POINTS)

        trusted_wrongly = " / ".join(
            str(sum(_outcome(e, w)[0] and _outcome(e, w)[2] for e in steps)) for w in POINTS
        )
        lines.append(
            f"| {METHOD_NAMES[method]} | {len(steps)} | "
            f"{sum(e.kind == 'centre' for e in steps)} | "
            f"{sum(e.kind == 'do-no-harm' for e in steps)} | "
            f"{statistics.median(e.search_margin for e in steps):.2f} → "
            f"{statistics.median(e.centre_margin for e in steps):.2f} | "
            f"{counts(0)} | {counts(1)} | {counts(2)} | {trusted_wrongly} |"
        )
    lines.append("")
    return lines


def edge_centre_examples(runs: Sequence[SubjectRun], limit: int = 16) -> list[str]:
    """Steps where the search's own point and the proposal do different things."""
    rows = []
    for r in runs:
        for e in r.edges:
            search, proposal = _outcome(e, "search"), _outcome(e, "proposal")
            if search == proposal:
                continue

            def cell(which: str, point: Point, margin: float | None, e: EdgeCentre = e) -> str:
                new = e.new[which]
                where = f"({point[0]:.2f}, {point[1]:.2f})"
                if margin is not None:
                    where += f", margin {margin:.2f}"
                return f"{where}: {short(e.proof[which])}; new trials: " + (
                    "; ".join(new.regressions) or "no regression"
                )

            margin = e.centre_margin if e.kind == "centre" else None
            # first: the robust choice avoids harm on the new trials; then the reverse
            rank = (0 if search[2] and not proposal[2] else 1 if proposal[2] else 2, r.seed)
            rows.append(
                (
                    rank,
                    f"| {r.exo} | {r.seed} | {r.label} | {METHOD_NAMES[e.method]} | "
                    f"{e.pair.value} | {cell('search', e.search, e.search_margin)} | "
                    f"{e.kind} | {cell('proposal', e.proposal, margin)} |",
                )
            )
    if not rows:
        return ["No step where the search's own point and the proposal differ in outcome.", ""]
    rows.sort(key=lambda x: x[0])
    shown = rows[:limit]
    return [
        f"Steps where the search's own point and the proposal differ in outcome (offered on "
        f"trials 3-5, regresses there, regresses on the new trials): {len(rows)}"
        + (
            f"; the first {limit} shown, those where only the search's point regresses on "
            "the new trials first"
            if len(rows) > limit
            else ", all shown"
        )
        + ". *Proposal*: `centre` or `do-no-harm` (see above).",
        "",
        "| exo | seed | subject | method | pair | search's own point | proposal | the proposed "
        "point |",
        "|---" * 8 + "|",
        *[row for _, row in shown],
        "",
    ]


def mapping_rows(runs: Sequence[SubjectRun]) -> list[str]:
    lines = [
        "| exo | seed | subject | mapping | accuracy % (trials 1-5 → new trials) | false "
        "switches/min | wrong mode % | verdict on trials 1-5 | on the new trials |",
        "|---" * 9 + "|",
    ]
    for r in runs:
        if r.kind != "misaligned" or r.mapping is None:
            continue
        for name, v, vn in (
            ("fitted (leave-one-trial-out)", r.mapping.fitted, r.mapping.fitted_new),
            ("paper Table II preset", r.mapping.preset, r.mapping.preset_new),
        ):
            lines.append(
                f"| {r.exo} | {r.seed} | {r.label} | {name} | {_feel(v, vn, 'acc')} | "
                f"{_feel(v, vn, 'fs')} | {_feel(v, vn, 'wm')} | {short(v)} | {short(vn)} |"
            )
    lines.append("")
    return lines


def _feel(v: Verdict | None, vn: Verdict | None, metric: str) -> str:
    parts = []
    for verdict in (v, vn):
        if verdict is None:
            parts.append("not judged")
            continue
        b, a = _metric(verdict.before, metric), _metric(verdict.after, metric)
        parts.append(
            arrow(
                b, a, fmt="{:.2f}" if metric == "fs" else "{:.1f}", worse_if_higher=metric != "acc"
            )
        )
    return " ; ".join(parts)


def mapping_control(runs: Sequence[SubjectRun]) -> list[str]:
    lines = [
        "| exo | group | subjects | mapping | offered on trials 1-5 | offered on new trials | "
        "accuracy % (trials 1-5) | false switches/min | wrong mode % | lost detections, "
        "subjects with any |",
        "|---" * 10 + "|",
    ]
    for exo in ("ewalk", "autonomyo"):
        for g in ("typical", "misaligned"):
            members = [r for r in runs if r.exo == exo and r.kind == g and r.mapping]
            if not members:
                continue
            for name, attr in (("fitted", "fitted"), ("preset", "preset")):
                vs = [getattr(r.mapping, attr) for r in members]
                vns = [getattr(r.mapping, attr + "_new") for r in members]
                judged = [v for v in vs if v is not None]
                before = pooled(v.before for v in judged)
                after = pooled(v.after for v in judged)
                losers = sum(lost_detections(v.before, v.after) > 0 for v in judged)
                acc = (_metric(before, "acc"), _metric(after, "acc"))
                lines.append(
                    f"| {exo} | {GROUP_NAMES[g]} | {len(members)} | {name} | "
                    f"{sum(v.offered for v in judged)} / {len(judged)} | "
                    f"{sum(v.offered for v in vns if v is not None)} / "
                    f"{sum(v is not None for v in vns)} | "
                    f"{arrow(*acc, worse_if_higher=False)} | "
                    f"{arrow(_metric(before, 'fs'), _metric(after, 'fs'), fmt='{:.2f}')} | "
                    f"{arrow(_metric(before, 'wm'), _metric(after, 'wm'))} | "
                    f"{losers} of {len(judged)} |"
                )
    lines.append("")
    return lines


def evidence_sections(
    runs: Sequence[SubjectRun], seeds: Sequence[int]
) -> tuple[list[str], dict[str, bool]]:
    """Sections 6 (tuning proposals) and 7 (the mapping) of docs/reproduction.md."""
    props_all = proposals(runs, [("all", m) for m in ("sba", "bo", "gsa")])
    props = proposals(runs, DEFAULT_CHAINS)
    skipped = Counter(
        m
        for r in runs
        for m in ("sba", "bo", "gsa")
        for step in r.chains[("all", m)].steps.values()
        if isinstance(step, str)
    )
    n = Counter((r.exo, r.kind) for r in runs)
    a1, ok_proof, ok_new = acceptance_offered(props)
    a2, ok_lift = lifted(runs)
    a3, ok_j, ok_search = bo_vs_gsa(runs)
    verdicts = {
        "offered proposals do no harm on trials 3-5": ok_proof,
        "offered proposals do no harm on new trials": ok_new,
        "affected pairs lifted ≥ 20 points (BO)": ok_lift,
        "BO's proposal J within 5 % of GSA's": ok_j,
        "BO's own search within 5 %": ok_search,
    }
    cohort_line = ", ".join(
        f"{exo} {GROUP_NAMES[g]} {n[(exo, g)]}"
        for exo in ("ewalk", "autonomyo")
        for g in GROUPS
        if n[(exo, g)]
    )
    lines = [
        "## 6. Trustworthy proposals (issue 16): what an offered proposal does on unseen trials",
        "",
        f"- **Cohorts**: seeds {', '.join(str(s) for s in seeds)}, both exoskeletons; per seed "
        "and exoskeleton the typical and outlier cohorts of the sections above and a "
        'light-seat cohort (`simulate_cohort(n, seed=…, profile="typical", light_seat=True)`: '
        "the typical cohort's first subjects with a seated foot load of 3-6 % BW, whose "
        "sit-to-stand used to produce a false stair descent). Subjects per group, seeds "
        f"pooled: {cohort_line}.",
        f"- **Trials**: every subject has {10} trials; trials 1-5 are the protocol of the "
        "sections above (tuning trains on 1-2, the proof judges on 3-5: `tune`'s "
        '`proof="auto"` uses the evaluation split, which holds 3 of each pair\'s '
        "transitions); trials 6-10 are **new trials** that neither the search nor the proof "
        "has seen — a proposal's verdict is only worth something if it holds there too.",
        "- **Runs**: every subject, every method, all three pairs (`exotune tune --pair all`, "
        "`tune_pairs`, strict J, BO 30 iterations seed 0). A pair not offered on its unseen "
        "trials is not chained into the set; the set has its own verdict. *As offered*: the "
        "set when its verdict offers it, else the thresholds in use (the defaults) — what a "
        "clinician can sign without naming a regression. The paper-protocol runs of the "
        "sections above (seed 0; here for both seeds) are proposals too and are included "
        "in the acceptance.",
        "",
        "### 6.1 What the user feels, before → after, as offered",
        "",
        "Pooled over the group's subjects: accuracy over all six transitions, false "
        "switches per minute of labelled time, time in a wrong mode as % of labelled time. "
        "Bold: worse than the defaults.",
        "",
        "On the proof's unseen trials (3-5):",
        "",
        *feel_table(runs, "proof"),
        "On the new trials (6-10):",
        "",
        *feel_table(runs, "new"),
        "### 6.2 Offered or not, and why",
        "",
        "All-pairs runs, both seeds. *pair*: each pair's own result (judged on trials 3-5 "
        "against the thresholds it started from); *set*: the multi-pair result. A verdict "
        "that is not offered is counted under every kind of regression it has, so the "
        "reason columns can add up to more than *not offered*. *changes nothing*: a changed "
        "threshold that detects and switches exactly as before on the unseen trials, with "
        "the same time in a wrong mode (within 0.05 s); *no change*: the proposal keeps the "
        "thresholds (the search found nothing better, or the do-no-harm rule kept them); "
        "*SBA not applicable*: eq. 5 gave no estimate in Ω (the pair is skipped).",
        "",
        *offered_table(props_all, skipped),
        *offered_by_group(props_all, runs),
        "### 6.3 Where something harms",
        "",
        "Every proposal (all-pairs and paper-protocol runs) that is **not offered because it "
        "regresses** on the proof's unseen trials, and what it would have done on the new "
        "trials had a clinician signed it anyway (the server lets a clinician approve it "
        "only by naming the regression):",
        "",
        *refused_harm_table(props),
        "### 6.4 Edge vs centre",
        "",
        "Each BO and GSA step of the all-pairs runs, J rebuilt on its training trials: the "
        "search's own best point (BO's lowest-J sample, GSA's grid minimum) against the "
        "centre of J's near-optimal region (within 1 % of the minimum, fine grid) that "
        "`tune` proposes instead. *Margin*: distance (deg, deg/s for W-S/S-W) to the edge "
        "of the near-optimal region, i.e. how far a new trial's ICF may move before J "
        "changes. *Regresses*: loses a detection, adds a false switch or adds wrong-mode "
        "time against the step's starting thresholds. *Proposal*: what `tune` returns — "
        "the centre, unless the centre did harm on the training trials (*do-no-harm "
        "choice*: `tune` then proposed the lowest-J evaluated point that does none, or kept "
        "the current thresholds). Cells *a / b / c*: the search's point / the centre / the "
        "proposal. The last column is the one that matters: a point the proof would offer "
        "that then harms on trials nobody has seen.",
        "",
        *edge_centre_table(runs),
        *edge_centre_examples(runs),
        "### 6.5 Acceptance (issue 16)",
        "",
        "1. No proposal as offered for approval (verdict offered) loses a detection or "
        "raises false switches per minute on unseen trials, for any subject (every "
        "offered pair result and multi-pair set of the default-objective runs above, both "
        "protocols, all methods):",
        *a1,
        "2. The outliers' affected pairs are still lifted: BO's offered set raises the "
        "affected pair's accuracy by ≥ 20 points on average (issue 3's bar), per "
        "exoskeleton and seed; SBA and GSA reported:",
        *a2,
        "3. BO's J within 5 % of the GSA grid minimum (from the same starting thresholds) "
        "for ≥ 80 % of the outliers' affected pairs, all pair steps reported, read twice: "
        "*the proposals* — J where BO proposes against J where GSA proposes "
        "(`TuningResult.best_j`, after the robust centre and the do-no-harm rule; the "
        "centre's fine grid covers Ω, so it finds a deeper basin that BO's 30 samples "
        "missed) — and *BO's own search* — the lowest J among its 30 samples against the "
        "grid minimum (issue 3's reading: what BO alone achieves):",
        *a3,
        "",
        "**Summary (issue 16)**: "
        + "; ".join(f"{k}: {'PASS' if v else 'FAIL'}" for k, v in verdicts.items())
        + ".",
        "",
    ]
    lines += mapping_section(runs)
    return lines, verdicts


def _by_transition(verdicts: Iterable[Verdict | None]) -> tuple[Counter[str], Counter[str]]:
    """Detections lost and won per transition type, summed over verdicts."""
    lost: Counter[str] = Counter()
    won: Counter[str] = Counter()
    for v in verdicts:
        if v is None:
            continue
        cb, ca = v.before.counts(), v.after.counts()
        for t in cb:
            lost[t.value] += max(0, cb[t].correct - ca[t].correct)
            won[t.value] += max(0, ca[t].correct - cb[t].correct)
    return lost, won


def _tally(counter: Counter[str]) -> str:
    return ", ".join(f"{t} {n}" for t, n in counter.items() if n) or "none"


def mapping_section(runs: Sequence[SubjectRun]) -> list[str]:
    mis = [r for r in runs if r.kind == "misaligned" and r.mapping]
    typ = [r for r in runs if r.kind == "typical" and r.mapping]
    plain = []
    for name, attr in (("fitted mapping", "fitted"), ("Table II preset", "preset")):
        v15 = [getattr(r.mapping, attr) for r in mis]
        vnew = [getattr(r.mapping, attr + "_new") for r in mis]
        vtyp = [getattr(r.mapping, attr) for r in typ]
        lost, won = _by_transition(v15)
        harmed = [
            r for r, v in zip(mis, v15, strict=True) if v and lost_detections(v.before, v.after)
        ]
        harmed_new = [
            r for r, v in zip(mis, vnew, strict=True) if v and lost_detections(v.before, v.after)
        ]
        typ_harmed = sum(bool(v and lost_detections(v.before, v.after)) for v in vtyp)
        plain.append(
            f"- **{name}**: offered for {sum(bool(v and v.offered) for v in v15)} of {len(mis)} "
            f"misaligned subjects on trials 1-5 and {sum(bool(v and v.offered) for v in vnew)} "
            f"on the new trials; it loses detections for {len(harmed)} of them on trials 1-5"
            + (
                f" ({', '.join(f'{r.exo} seed {r.seed} {r.code}' for r in harmed)})"
                if harmed
                else ""
            )
            + f" and for {len(harmed_new)} on the new trials. Detections on trials 1-5, summed "
            f"over the misaligned subjects: lost {_tally(lost)}; won {_tally(won)}. On the "
            f"typical subjects it loses detections for {typ_harmed} of {len(vtyp)} and is "
            f"offered for {sum(bool(v and v.offered) for v in vtyp)}."
        )
    w = [r.mapping.fitted_weights for r in mis if r.mapping.fitted_weights]  # type: ignore[union-attr]
    entries = [r.mapping.band_entries for r in mis if r.mapping.band_entries]  # type: ignore[union-attr]
    if w:

        def med(k: int) -> str:
            return f"{statistics.median(x[k] for x in w):.3g}"

        plain.append(
            "- **Why the fitted mapping harms**: fitted on the subject's stair-ascent cycles "
            "against a normative stair-ascent curve (a population's mean cycle, not the "
            "subject's own anatomical angle), its weights are, median "
            f"over the misaligned subjects: w₀ {med(0)}°, w₁ (angle) {med(1)}, w₂ (velocity) "
            f"{med(2)} s, w₃ (acceleration) {med(3)} s², where undoing the simulated "
            "misalignment (gain 1.25-1.35) needs w₁ ≈ 0.74-0.8 and no derivative term. "
            "Applied to every sample, the derivative terms turn sensor noise and the fast "
            "sit-down and stand-up into angle swings"
            + (
                ": on trials 1-5 the mapped thigh enters the THR band "
                f"{sum(e[1] for e in entries)} times where the measured one enters it "
                f"{sum(e[0] for e in entries)} times (the Table II preset: "
                f"{sum(e[2] for e in entries)})"
                if entries
                else ""
            )
            + "; the detections lost are counted above. The paper's Table II preset has "
            "w₁ = 0.67, w₂ = 0.033 s and w₃ = 3.1e-4 s² (it shrinks the angle too, which keeps "
            "the misaligned stair swings out of the THR band: where it is not offered, it "
            "costs other transitions)."
        )
    return [
        "## 7. The misalignment mapping's effect (issue 16, item 7)",
        "",
        "The misaligned outliers (measured angle = gain·θ + offset, gain 1.25-1.35, offset "
        "3-6°) and, as a control, the typical subjects; both seeds. The mapping is judged "
        "as `exotune map fit` and `map apply` judge it (`exotune.core.misalignment.proof`), "
        "with the default thresholds (Table I): *fitted* — weights fitted on the "
        "stair-ascent cycles against the Bovi stair-ascent reference (the CLI's defaults), "
        "judged by leave-one-trial-out on trials 1-5 (`cross_validate_fit`), and the "
        "weights fitted on trials 1-5 judged on the new trials 6-10; *preset* — the paper's "
        "Table II weights on trials 1-5 and on 6-10 (`judge_weights`). Cells: trials 1-5 ; "
        "new trials, before → after; bold where worse.",
        "",
        *mapping_rows(runs),
        "Summary, misaligned and typical subjects:",
        "",
        *mapping_control(runs),
        "**Plainly**:",
        "",
        *plain,
        "",
    ]
