"""Reproduction of the paper's tuning results on simulated cohorts; writes docs/reproduction.md.

Run: ``.venv/bin/python benchmarks/reproduce.py`` (about 15 minutes on a 2-core machine;
``--quick`` runs 2 typical + 4 outlier + 1 light-seat subjects per exoskeleton and seed into
a temporary directory as a smoke test). Progress goes to stderr.

Sections 1-5 (the paper's results, issue 3): per exoskeleton (ewalk, autonomyo) and
profile (typical, outlier), 10 simulated subjects, seed 0 (the cohorts of
docs/accuracy.md), 5 protocol trials each. For every subject the pairs are tuned one
after another in the order W-S/S-W, W-SA/SA-W, W-SD/SD-W, as ``exotune tune --pair all``
does (``tune_pairs``: each pair starts from the set so far; a pair not offered on its
unseen trials is not chained), once with SBA, once with BO (30 iterations, seed 0) and
once with GSA; GSA also runs on every BO step from the same starting thresholds, so BO's
J can be compared with the grid minimum. Training: trials 1-2 (the default split),
evaluation (the proof's unseen trials): trials 3-5.

BO and GSA minimize exotune's default objective (``objective="strict"``, see
``exotune.core.tuning.objective``). For the outlier cohorts under the paper protocol
BO and GSA are run again with ``objective="guarded"`` and ``objective="paper"``
(Algorithm 2 exactly), so the report can show what the guard and the switch cost change.

Sections 6-7 (issue 16): the same runs on seeds 0 and 1, with a light-seat cohort added,
and 5 new trials per subject (6-10) that neither tuning nor its proof sees: what a
proposal offered for signing does on unseen trials, edge vs centre, and the
misalignment mapping's effect (``reproduce_evidence``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib as mpl

mpl.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from exotune.core.accuracy import AccuracyReport, lost_detections  # noqa: E402
from exotune.core.pipeline import ProcessedTrial, evaluate, process_trial  # noqa: E402
from exotune.core.sim import simulate_cohort  # noqa: E402
from exotune.core.tuning import (  # noqa: E402
    BoConfig,
    BoState,
    Observation,
    TuningError,
    TuningResult,
    grid_axis,
    split_trials,
    surrogate_grid,
    tune,
    tune_pairs,
)
from exotune.core.types import TRANSITIONS, Pair, ThresholdSet, Transition  # noqa: E402
from exotune.core.verdict import Verdict  # noqa: E402
from reproduce_evidence import (  # noqa: E402
    EdgeCentre,
    MappingRun,
    edge_and_centre,
    evidence_sections,
    j_ratio,
    mapping_run,
    search_min_j,
    why_not,
)
from reproduce_loto import FEW_OUTLIERS, FEW_TYPICAL, FewRun, few_trials_run, loto_section  # noqa: E402

EXOS = ("ewalk", "autonomyo")
PROFILES = ("typical", "outlier")
SEED = 0  # sections 1-5
SEEDS = (0, 1)  # sections 6-7
N_SUBJECTS = 10
N_LIGHT_SEAT = 5
N_TRIALS = 5
N_NEW_TRIALS = 5  # trials 6-10: seen by neither the search nor the proof
BO_ITERATIONS = 30
BO_SEED = 0
#: The pair each outlier kind gets wrong with the default thresholds (docs/accuracy.md).
AFFECTED = {
    "low_stair_flexion": Pair.STAIR_ASCENT,
    "small_step_descent": Pair.STAIR_DESCENT,
    "slow_sit": Pair.SIT,
    "misaligned": Pair.STAIR_ASCENT,
}
J_TOLERANCE = 0.05  # BO's best J within 5 % of the grid minimum
MIN_GAIN_POINTS = 20.0
MAX_LOST = 1
VARIANTS = ("paper", "all")
METHODS = ("sba", "bo", "gsa")
#: Chains that minimize another J than the default; outlier cohorts of seed 0, paper
#: protocol only. Every other chain uses the default ``objective="strict"``.
OTHER_J = {
    "bo_gj": ("bo", "guarded"),
    "gsa_gj": ("gsa", "guarded"),
    "bo_pj": ("bo", "paper"),
    "gsa_pj": ("gsa", "paper"),
}
MIN_J_SHARE = 0.8

# The paper's numbers, as its text states them (LaTeX "\%" written as "%").
PAPER_MEDIAN = {
    "ewalk": (100, 90, 100, 90, 100, 100),
    "autonomyo": (80, 80, 90, 100, 70, 70),
}
PAPER_MEDIAN_QUOTE = (
    "For the eWalk experiments, the median detection accuracies were: 100%, 90%, 100%, "
    "90%, 100%, and 100% for W-S, S-W, W-SA, SA-W, W-SD, and SD-W, respectively. For "
    "autonomyo, the accuracies were 80%, 80%, 90%, 100%, 70%, and 70%."
)
PAPER_TUNING_QUOTE = (
    "Specifically, for eWalk, SBA improved transition accuracies for W-S from 92% to 94%, "
    "S-W from 86% to 90%, and SA-W from 80% to 88%. BO achieved the same increases for W-S, "
    "S-W, and SA-W, while further increasing W-SD accuracy to 96% and SD-W accuracy to 98%. "
    "For autonomyo, SBA showed no improvement, while BO enhanced accuracy across all "
    "transitions: W-S from 77.5% to 90%, S-W from 75% to 90%, W-SD from 77.5% to 87.5%, "
    "and SD-W from 75% to 82.5%."
)
#: (before, after SBA, after BO) per transition as stated; None where the text is silent.
PAPER_MEAN: dict[str, dict[Transition, tuple[float | None, float | None, float | None]]] = {
    "ewalk": {
        Transition.W_S: (92, 94, 94),
        Transition.S_W: (86, 90, 90),
        Transition.W_SA: (None, None, None),
        Transition.SA_W: (80, 88, 88),
        Transition.W_SD: (None, None, 96),
        Transition.SD_W: (None, None, 98),
    },
    "autonomyo": {
        Transition.W_S: (77.5, 77.5, 90),
        Transition.S_W: (75, 75, 90),
        Transition.W_SA: (None, None, None),
        Transition.SA_W: (None, None, None),
        Transition.W_SD: (77.5, 77.5, 87.5),
        Transition.SD_W: (75, 75, 82.5),
    },
}
PAPER_GSA_QUOTES = (
    "Both methods converge to similar thresholds, but BO achieves this in 30 iterations "
    "versus the 100 needed for GSA to evaluate the objective function.",
    "In terms of computation cost, both BO and GSA were run 10 times per subject on the same "
    "machine with an Apple M1 processor (8-core CPU, 7-core GPU, and 8GB RAM) keeping track "
    "of inference time. Fig. [ref] shows that, on average, GSA took four times longer than BO to "
    "optimize the thresholds, emphasizing BO's computational efficiency.",
    "BO eliminates expert input and shows to be four times faster than GSA [...], achieving "
    "high performance at low computational cost, completing optimization in 2 minutes on a PC.",
)


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- running


@dataclass
class Chain:
    """One method applied to a list of pairs by ``tune_pairs``, from the defaults.

    ``thresholds`` is the set ``tune_pairs`` proposes (pairs not offered on their own
    unseen trials are not chained into it); ``offered`` is that set when its verdict
    offers it, else the defaults: what a clinician can sign without naming a regression.
    Reports: ``report``/``offered_report`` on the evaluation trials 3-5, ``fresh``/
    ``fresh_offered`` on the new trials 6-10.
    """

    thresholds: ThresholdSet
    offered: ThresholdSet
    proof: Verdict | None
    report: AccuracyReport
    offered_report: AccuracyReport
    fresh: AccuracyReport
    fresh_offered: AccuracyReport
    steps: dict[Pair, TuningResult | str]  # str: why the pair was not tuned (SBA)
    bases: dict[Pair, ThresholdSet] = field(default_factory=dict)  # each step's start
    pair_new: dict[Pair, tuple[AccuracyReport, AccuracyReport]] = field(default_factory=dict)
    gsa_same_base: dict[Pair, TuningResult] = field(default_factory=dict)  # BO chains


@dataclass
class SubjectRun:
    """Everything measured for one simulated subject."""

    exo: str
    profile: str  # "typical", "outlier" or "light_seat"
    code: str
    kind: str  # outlier kind, "typical" or "light_seat"
    seed: int
    default: AccuracyReport  # trials 3-5
    default_new: AccuracyReport  # trials 6-10
    selected: tuple[Pair, ...]  # pairs the default thresholds miss on the training trials
    chains: dict[tuple[str, str], Chain] = field(default_factory=dict)
    edges: list[EdgeCentre] = field(default_factory=list)
    mapping: MappingRun | None = None
    few: FewRun | None = None  # the same subject with only 2-3 labelled trials (section 8)

    @property
    def affected(self) -> Pair | None:
        return AFFECTED.get(self.kind)

    @property
    def label(self) -> str:
        if self.profile == "outlier":
            return f"{self.code} ({self.kind})"
        if self.profile == "light_seat":
            return f"{self.code} (light seat)"
        return self.code

    def report(self, variant: str, method: str) -> AccuracyReport:
        return self.default if method == "default" else self.chains[(variant, method)].report

    def bo_pair(
        self, variant: str, pair: Pair, method: str = "bo"
    ) -> tuple[TuningResult, TuningResult] | None:
        """BO's step on ``pair`` in ``variant`` and GSA from the same thresholds, if tuned.

        ``method="bo_pj"`` / ``"bo_gj"``: the same with Algorithm 2's / the guarded J.
        """
        chain = self.chains[(variant, method)]
        bo = chain.steps.get(pair)
        if not isinstance(bo, TuningResult):
            return None
        return bo, chain.gsa_same_base[pair]


def not_tuned_reason(
    method: str, pair: Pair, processed: list[ProcessedTrial], base: ThresholdSet
) -> str:
    """Why ``pair`` cannot be tuned on these trials (SBA's estimate), as tune says it."""
    try:
        tune(method, pair, processed, base)
    except TuningError as exc:
        return str(exc)
    raise AssertionError(f"{pair.value} can be tuned alone but not in the run")


def run_chain(
    method: str,
    pairs: Sequence[Pair],
    processed: list[ProcessedTrial],
    base: ThresholdSet,
    evaluation: list[ProcessedTrial],
    fresh: list[ProcessedTrial],
    objective: str = "strict",
) -> Chain:
    steps: dict[Pair, TuningResult | str] = {}
    bases: dict[Pair, ThresholdSet] = {}
    th, proof = base, None
    multi = None
    if pairs:
        try:
            multi = tune_pairs(
                method,
                list(pairs),
                processed,
                base,
                iterations=BO_ITERATIONS,
                seed=BO_SEED,
                objective=objective,
            )
        except TuningError:
            if method != "sba":
                raise
            # SBA cannot estimate any of the pairs: each stays as it is
            steps = {p: not_tuned_reason(method, p, processed, base) for p in pairs}
    if multi is not None:
        steps.update(multi.skipped)
        for r in multi.results:  # the set each step started from, as tune_pairs chains it
            bases[r.pair] = th
            steps[r.pair] = r
            if len(pairs) == 1 or r.proof is None or r.proof.offered:
                th = r.thresholds
        assert th.as_dict() == multi.thresholds.as_dict()
        proof = multi.proof
        steps = {p: steps[p] for p in pairs if p in steps}
    offered = th if proof is not None and proof.offered else base
    chain = Chain(
        thresholds=th,
        offered=offered,
        proof=proof,
        report=evaluate(evaluation, th),
        offered_report=evaluate(evaluation, offered),
        fresh=evaluate(fresh, th),
        fresh_offered=evaluate(fresh, offered),
        steps=steps,
        bases=bases,
    )
    for pair, step in steps.items():
        if not isinstance(step, TuningResult):
            continue
        assert step.proof is not None, pair
        assert step.proof.basis == "evaluation trials", pair
        chain.pair_new[pair] = (evaluate(fresh, bases[pair]), evaluate(fresh, step.thresholds))
        if method == "bo":
            chain.gsa_same_base[pair] = tune(
                "gsa", pair, processed, bases[pair], objective=objective
            )
    return chain


def run_subject(
    exo: str,
    profile: str,
    code: str,
    kind: str,
    seed: int,
    processed: list[ProcessedTrial],
    fresh: list[ProcessedTrial],
) -> SubjectRun:
    base = ThresholdSet.default(exo)
    train, evaluation = processed[:2], processed[2:]
    for pair in Pair:  # the default split is trials 1-2 / 3-5 for every pair of the protocol
        train_split, eval_split, _ = split_trials(processed, pair)
        assert [id(p) for p in train_split] == [id(p) for p in train], code
        assert [id(p) for p in eval_split] == [id(p) for p in evaluation], code
    on_train = evaluate(train, base).counts()
    selected = tuple(
        p for p in Pair if any(on_train[t].correct < on_train[t].total for t in p.transitions)
    )
    run = SubjectRun(
        exo,
        profile,
        code,
        kind,
        seed,
        evaluate(evaluation, base),
        evaluate(fresh, base),
        selected,
    )
    for variant, pairs in (("paper", selected), ("all", tuple(Pair))):
        for method in METHODS:
            run.chains[(variant, method)] = run_chain(
                method, pairs, processed, base, evaluation, fresh
            )
    if profile == "outlier" and seed == SEED:  # other objectives, side by side
        for name, (method, objective) in OTHER_J.items():
            run.chains[("paper", name)] = run_chain(
                method, selected, processed, base, evaluation, fresh, objective=objective
            )
    for method in ("bo", "gsa"):
        chain = run.chains[("all", method)]
        for pair, step in chain.steps.items():
            if isinstance(step, TuningResult):
                train_p = split_trials(processed, pair)[0]
                run.edges.append(
                    edge_and_centre(step, chain.bases[pair], train_p, evaluation, fresh)
                )
    if kind in ("typical", "misaligned"):
        run.mapping = mapping_run([p.trial for p in processed], [p.trial for p in fresh], exo)
    return run


def simulated(
    n: int, seed: int, exo: str, profile: str
) -> list[tuple[str, str, list[ProcessedTrial], list[ProcessedTrial]]]:
    """``(code, kind, trials 1-5, trials 6-10)`` per subject of one cohort, processed."""
    base = ThresholdSet.default(exo)
    cohort = simulate_cohort(
        n,
        seed=seed,
        exo_model=exo,
        profile="typical" if profile == "light_seat" else profile,
        n_trials=N_TRIALS + N_NEW_TRIALS,
        light_seat=profile == "light_seat",
    )
    out = []
    for params, sims in cohort:
        processed = [process_trial(s.trial, base) for s in sims]
        kind = "light_seat" if profile == "light_seat" else params.outlier_kind or "typical"
        out.append((params.code, kind, processed[:N_TRIALS], processed[N_TRIALS:]))
    return out


def run_all(n_typical: int, n_outlier: int, n_light: int, seeds: Sequence[int]) -> list[SubjectRun]:
    runs: list[SubjectRun] = []
    for seed in seeds:
        for exo in EXOS:
            for profile, n in (
                ("typical", n_typical),
                ("outlier", n_outlier),
                ("light_seat", n_light),
            ):
                start = time.perf_counter()
                subjects = simulated(n, seed, exo, profile)
                log(
                    f"seed {seed} {exo}/{profile}: simulated {n} subjects in "
                    f"{time.perf_counter() - start:.1f} s"
                )
                few = {"outlier": FEW_OUTLIERS, "typical": FEW_TYPICAL}.get(profile, 0)
                for k, (code, kind, processed, fresh) in enumerate(subjects):
                    start = time.perf_counter()
                    run = run_subject(exo, profile, code, kind, seed, processed, fresh)
                    if k < few:
                        run.few = few_trials_run(
                            exo, seed, code, kind, processed, fresh,
                            iterations=BO_ITERATIONS, bo_seed=BO_SEED,
                        )  # fmt: skip
                    runs.append(run)
                    offered = {m: run.chains[("all", m)].proof for m in METHODS}
                    log(
                        f"  {exo} {run.label}: {time.perf_counter() - start:.1f} s, tuned "
                        f"{[p.value for p in run.selected]}; overall default "
                        f"{run.default.overall().accuracy:.0f} % → "
                        + ", ".join(
                            f"{m}/all {run.report('all', m).overall().accuracy:.0f} % "
                            f"({'offered' if v and v.offered else 'not offered'})"
                            for m, v in offered.items()
                        )
                    )
    return runs


# --------------------------------------------------------------------------- numbers


def pct(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.1f}"


def accuracy(report: AccuracyReport, transitions: Sequence[Transition]) -> float:
    counts = report.counts()
    correct = sum(counts[t].correct for t in transitions)
    total = sum(counts[t].total for t in transitions)
    return 100.0 * correct / total if total else math.nan


def worst_change(before: AccuracyReport, after: AccuracyReport) -> tuple[int, Transition]:
    """Most negative change in correct counts of one transition type, and which."""
    cb, ca = before.counts(), after.counts()
    deltas = [(ca[t].correct - cb[t].correct, t) for t in TRANSITIONS]
    return min(deltas, key=lambda d: (d[0], TRANSITIONS.index(d[1])))


def net_change(before: AccuracyReport, after: AccuracyReport) -> int:
    return after.overall().correct - before.overall().correct


def cohort(runs: Sequence[SubjectRun], exo: str, profile: str) -> list[SubjectRun]:
    return [r for r in runs if r.exo == exo and r.profile == profile]


def stats_row(
    runs: Sequence[SubjectRun], variant: str, method: str, t: Transition
) -> tuple[float, float]:
    values = [accuracy(r.report(variant, method), [t]) for r in runs]
    return statistics.fmean(values), statistics.median(values)


def affected_acc(run: SubjectRun, variant: str, method: str) -> float:
    assert run.affected is not None
    return accuracy(run.report(variant, method), run.affected.transitions)


# --------------------------------------------------------------------------- plots


def save(fig: plt.Figure, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    log(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB)")


def plot_accuracy(runs: Sequence[SubjectRun], path: Path) -> None:
    fig, axes = plt.subplots(2, 1, figsize=(10, 7.5), sharex=True)
    bars_spec = (
        ("paper", "default", "default thresholds", "#9e9e9e", ""),
        ("paper", "sba", "SBA", "#f0a030", ""),
        ("paper", "bo", "BO", "#3070c0", ""),
        ("all", "bo", "BO, all three pairs tuned", "#a8c4ea", "//"),
        ("paper", "bo_pj", "BO, Algorithm 2's J (paper objective)", "#c04040", ".."),
    )
    x = np.arange(len(TRANSITIONS))
    width = 0.16
    for ax, exo in zip(axes, EXOS, strict=True):
        group = cohort(runs, exo, "outlier")
        for k, (variant, method, name, color, hatch) in enumerate(bars_spec):
            means = [stats_row(group, variant, method, t)[0] for t in TRANSITIONS]
            offset = (k - (len(bars_spec) - 1) / 2) * width
            bars = ax.bar(
                x + offset,
                means,
                width,
                label=name,
                color=color,
                hatch=hatch,
                edgecolor="#555555",
                linewidth=0.4,
            )
            ax.bar_label(bars, fmt="%.0f", fontsize=6, padding=1)
        ax.set_title(
            f"{exo}: outlier cohort ({len(group)} subjects), evaluation trials 3-5", fontsize=11
        )
        ax.set_ylim(0, 130)
        ax.set_ylabel("mean accuracy (%)")
        ax.grid(axis="y", alpha=0.3)
    axes[1].set_xticks(x, [t.value for t in TRANSITIONS])
    axes[0].legend(loc="upper center", fontsize=8, ncol=3)
    fig.tight_layout()
    save(fig, path)


def grid_from_trace(result: TuningResult) -> tuple[np.ndarray, np.ndarray]:
    axis = grid_axis(result.pair)
    index = {round(float(v), 6): i for i, v in enumerate(axis)}
    j = np.full((len(axis), len(axis)), np.nan)
    for row in result.trace:
        x, y = row["thresholds"]
        j[index[round(y, 6)], index[round(x, 6)]] = row["j"]
    return axis, j  # [i_y, i_x]


def bo_state(result: TuningResult) -> BoState:
    history = tuple(
        Observation((r["thresholds"][0], r["thresholds"][1]), r["j"], r["source"])
        for r in result.trace
    )
    warm = tuple((o.x, o.source) for o in history if o.source in ("current", "sba"))
    config = BoConfig(result.pair, iterations=BO_ITERATIONS, seed=BO_SEED)
    return BoState(config, warm, history)


def plot_landscape(run: SubjectRun, pair: Pair, path: Path) -> None:
    found = run.bo_pair("paper", pair)
    assert found is not None
    bo, gsa = found
    axis, j = grid_from_trace(gsa)
    go, back = pair.transitions
    step = float(axis[1] - axis[0])
    extent = (axis[0] - step / 2, axis[-1] + step / 2, axis[0] - step / 2, axis[-1] + step / 2)
    surrogate = surrogate_grid(bo_state(bo), n=60)
    low, high = pair.bounds_deg
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.6))
    panels = (
        (axes[0], j, extent, f"GSA: J on the {len(axis)}×{len(axis)} grid (log colour)", True),
        (axes[1], surrogate.mean, (low, high, low, high), "BO: GP surrogate mean", False),
    )
    pts = np.array([r["thresholds"] for r in bo.trace])
    bx, by = min(bo.trace, key=lambda r: r["j"])["thresholds"]
    gx, gy = min(gsa.trace, key=lambda r: r["j"])["thresholds"]
    cx, cy = bo.pair_values
    for ax, values, ext, title, log_scale in panels:
        norm = None
        if log_scale:
            positive = values[values > 0]
            norm = LogNorm(vmin=float(positive.min()), vmax=float(np.nanmax(values)))
        im = ax.imshow(values, origin="lower", extent=ext, aspect="auto", cmap="viridis", norm=norm)
        fig.colorbar(im, ax=ax, label="J on training trials 1-2")
        ax.plot(pts[:, 0], pts[:, 1], "-", color="white", lw=0.6, alpha=0.5)
        ax.scatter(
            pts[:, 0],
            pts[:, 1],
            s=16,
            c="white",
            edgecolors="black",
            linewidths=0.5,
            label="BO samples (numbered)",
        )
        for k, (px, py) in enumerate(pts, start=1):
            ax.annotate(
                str(k),
                (px, py),
                xytext=(3, 3),
                textcoords="offset points",
                fontsize=7,
                color="white",
            )
        ax.scatter(
            [gx],
            [gy],
            marker="s",
            s=120,
            facecolors="none",
            edgecolors="red",
            linewidths=2,
            label=f"GSA grid minimum ({gx:.1f}, {gy:.1f}), J = {search_min_j(gsa):.3f}",
        )
        ax.scatter(
            [bx],
            [by],
            marker="*",
            s=240,
            c="orange",
            edgecolors="black",
            label=f"BO's best sample ({bx:.1f}, {by:.1f}), J = {search_min_j(bo):.3f}",
        )
        ax.scatter(
            [cx],
            [cy],
            marker="D",
            s=90,
            c="cyan",
            edgecolors="black",
            label=f"BO's proposal: robust centre ({cx:.2f}, {cy:.2f}), J = {bo.best_j:.3f}",
        )
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_xlabel(f"threshold {go.value} (deg)")
        ax.set_ylabel(f"threshold {back.value} (deg)")
        ax.set_title(title, fontsize=10)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), fontsize=7, ncol=2)
    fig.suptitle(
        f"{run.exo} {run.code} ({run.kind}), pair {pair.value}: BO (30 iterations) vs GSA, "
        "default (strict) J",
        fontsize=11,
    )
    fig.tight_layout()
    save(fig, path)


def plot_convergence(runs: Sequence[SubjectRun], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharey=True)
    for ax, exo in zip(axes, EXOS, strict=True):
        for run in cohort(runs, exo, "outlier"):
            found = run.bo_pair("paper", run.affected) if run.affected else None
            if found is None:
                continue
            bo, gsa = found
            best = [row["best_j"] / search_min_j(gsa) for row in bo.trace]
            ax.plot(
                range(1, len(best) + 1),
                best,
                marker=".",
                ms=3,
                lw=1,
                label=f"{run.code} {run.kind}",
            )
        ax.axhline(1.0, ls="--", color="black", lw=1.2, label="GSA grid minimum")
        ax.axhline(1.0 + J_TOLERANCE, ls=":", color="gray", lw=1, label="GSA minimum + 5 %")
        ax.set_yscale("log")
        ax.set_xlabel("BO iteration")
        ax.set_title(f"{exo}: outlier subjects, affected pair (strict J)", fontsize=11)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("best J so far / GSA minimum")
    axes[1].legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    save(fig, path)


# --------------------------------------------------------------------------- report


def sba_reason(message: str) -> str:
    if "outside the search space" in message:
        return "estimate outside Ω"
    if "opposite signs" in message:
        return "sign flip (mean ± std changes sign)"
    if "about zero" in message:
        return "denominator about zero"
    if "cycle" in message or "labelled" in message or "not all finite" in message:
        return "too few transition cycles"
    if "TH_tr" in message or "no population ICF statistics" in message:
        return "no population statistics"
    return "other"


COLUMNS = (
    ("paper", "default", "default"),
    ("paper", "sba", "SBA"),
    ("paper", "bo", "BO"),
    ("all", "sba", "SBA all"),
    ("all", "bo", "BO all"),
)


def mean_median_tables(runs: Sequence[SubjectRun], exo: str) -> list[str]:
    typical, outlier = cohort(runs, exo, "typical"), cohort(runs, exo, "outlier")
    head = " | ".join(f"typical: {c[2]}" if i == 0 else c[2] for i, c in enumerate(COLUMNS))
    head2 = " | ".join(f"outlier: {c[2]}" if i == 0 else c[2] for i, c in enumerate(COLUMNS))
    lines = [f"### {exo}", ""]
    for which, idx in (("Mean", 0), ("Median", 1)):
        lines += [
            f"{which} over subjects of the per-subject accuracy (%), evaluation trials 3-5:",
            "",
            f"| transition | {head} | {head2} | paper ({which.lower()}) |",
            "|---" * (2 + 2 * len(COLUMNS)) + "|",
        ]
        for i, t in enumerate(TRANSITIONS):
            cells = [
                pct(stats_row(group, v, m, t)[idx])
                for group in (typical, outlier)
                for v, m, _ in COLUMNS
            ]
            if idx == 1:
                paper = f"{PAPER_MEDIAN[exo][i]} (default)"
            else:
                b, s, o = PAPER_MEAN[exo][t]
                stated = [
                    (n, v) for n, v in (("default", b), ("SBA", s), ("BO", o)) if v is not None
                ]
                paper = " → ".join(f"{n} {v:g}" for n, v in stated) if stated else "not stated"
            lines.append(f"| {t.value} | " + " | ".join(cells) + f" | {paper} |")
        lines.append("")
    return lines


def subject_table(runs: Sequence[SubjectRun], exo: str, profile: str) -> list[str]:
    lines = [
        f"#### {exo}, {profile}",
        "",
        "| subject | tuned (paper protocol) | "
        + " | ".join(p.value for p in Pair)
        + " | worst Δ | net Δ | lost | worst Δ (all) | net Δ (all) | lost (all) | "
        "verdict / verdict (all) |",
        "|---" * 12 + "|",
    ]
    for run in cohort(runs, exo, profile):
        paper, every = run.report("paper", "bo"), run.report("all", "bo")
        cells = []
        for pair in Pair:
            b = accuracy(run.default, pair.transitions)
            a, c = accuracy(paper, pair.transitions), accuracy(every, pair.transitions)
            cell = f"{b:.0f} → {a:.0f} / {c:.0f}"
            cells.append(f"**{cell}**" if round(a) != round(b) or round(c) != round(b) else cell)
        stats = []
        for after in (paper, every):
            delta, t = worst_change(run.default, after)
            stats += [
                f"{delta:+d} ({t.value})" if delta < 0 else "0",
                f"{net_change(run.default, after):+d}",
                str(lost_detections(run.default, after)),
            ]
        verdicts = " / ".join(verdict_word(run.chains[(v, "bo")].proof) for v in ("paper", "all"))
        tuned = ", ".join(p.value for p in run.selected) or "none"
        lines.append(f"| {run.label} | {tuned} | " + " | ".join([*cells, *stats, verdicts]) + " |")
    lines.append("")
    return lines


def verdict_word(proof: Verdict | None) -> str:
    """The proof's verdict in a word or two (— when nothing was tuned)."""
    if proof is None:
        return "—"
    return "offered" if proof.offered else "not: " + ", ".join(why_not(proof))


def pass_fail(ok: bool) -> str:
    return "**PASS**" if ok else "**FAIL**"


def acceptance(
    runs: Sequence[SubjectRun], variant: str, method: str = "bo"
) -> tuple[list[str], list[bool]]:
    """Lines and verdicts of the three acceptance criteria for one variant.

    ``method="bo_pj"`` / ``"bo_gj"``: BO (and GSA for criterion 3) minimizing Algorithm 2's /
    the guarded J. The reports are the proposed sets (before the proof's verdict).
    """
    lines: list[str] = []
    verdicts: list[bool] = []
    rows1, rows2, rows3 = [], [], []
    for exo in EXOS:
        group = cohort(runs, exo, "outlier")
        before = [affected_acc(r, variant, "default") for r in group]
        after = [affected_acc(r, variant, method) for r in group]
        gain = statistics.fmean(a - b for a, b in zip(after, before, strict=True))
        ok1 = gain >= MIN_GAIN_POINTS
        rows1.append(
            f"     - {exo}: {statistics.fmean(before):.1f} % → {statistics.fmean(after):.1f} %, "
            f"mean gain {gain:+.1f} points (per subject "
            + ", ".join(f"{a - b:+.0f}" for a, b in zip(after, before, strict=True))
            + f") — {pass_fail(ok1)}"
        )
        worst = [worst_change(r.default, r.report(variant, method)) for r in group]
        lost = [lost_detections(r.default, r.report(variant, method)) for r in group]
        ok2 = max(lost) <= MAX_LOST and min(d for d, _ in worst) >= -MAX_LOST
        rows2.append(
            f"     - {exo}: worst change per subject "
            + ", ".join(
                f"{r.code} {d:+d}" + (f" {t.value}" if d < 0 else "")
                for r, (d, t) in zip(group, worst, strict=True)
            )
            + "; lost detections per subject "
            + ", ".join(str(n) for n in lost)
            + f" — {pass_fail(ok2)}"
        )
        within, missed = 0, []
        for r in group:
            found = r.bo_pair(variant, r.affected, method) if r.affected else None
            if found is None:
                missed.append(f"{r.code} (pair not tuned)")
                continue
            ratio = j_ratio(*found)
            if ratio <= 1 + J_TOLERANCE:
                within += 1
            else:
                missed.append(f"{r.code} {r.kind} {ratio:.2f}")
        ok3 = within / len(group) >= MIN_J_SHARE
        rows3.append(
            f"     - {exo}: {within} of {len(group)} ({100 * within / len(group):.0f} %)"
            + (f"; not within (BO/GSA): {', '.join(missed)}" if missed else "")
            + f" — {pass_fail(ok3)}"
        )
        verdicts += [ok1, ok2, ok3]
    lines += [
        "  1. BO raises the affected pair's pooled evaluation accuracy by ≥ 20 points on average:",
        *rows1,
        "  2. BO never lowers a subject's accuracy by more than one transition (worst change "
        "in correct detections of one transition type, all six types; lost detections = "
        "detected before, missed after; both must stay ≤ 1):",
        *rows2,
        "  3. BO's lowest sampled J within 5 % of the GSA grid minimum (or better) for ≥ 80 % "
        "of outlier subjects (affected pair; the searches' own minima, before the robust "
        "centre):",
        *rows3,
    ]
    return lines, verdicts


def overall_table(runs: Sequence[SubjectRun]) -> list[str]:
    """Mean over subjects of the accuracy over all 18 evaluation transitions."""
    columns = [(v, m) for v in VARIANTS for m in METHODS]
    names = {"sba": "SBA", "bo": "BO", "gsa": "GSA"}
    lines = [
        "All six transitions together (mean over subjects of the accuracy on all 18 "
        "evaluation transitions, %, the proposed sets; GSA = the grid search instead of BO; "
        "*BO guarded J* / *BO paper J*: BO on the guarded J / on Algorithm 2's J, paper "
        "protocol, outlier cohorts only):",
        "",
        "| exo | cohort | default | "
        + " | ".join(f"{names[m]}{' all' if v == 'all' else ''}" for v, m in columns)
        + " | BO guarded J | BO paper J |",
        "|---" * (5 + len(columns)) + "|",
    ]
    for exo in EXOS:
        for profile in PROFILES:
            group = cohort(runs, exo, profile)
            cells = [statistics.fmean(r.default.overall().accuracy for r in group)]
            cells += [
                statistics.fmean(r.report(v, m).overall().accuracy for r in group)
                for v, m in columns
            ]
            cells += [
                statistics.fmean(r.report("paper", m).overall().accuracy for r in group)
                if profile == "outlier"
                else math.nan
                for m in ("bo_gj", "bo_pj")
            ]
            lines.append(f"| {exo} | {profile} | " + " | ".join(pct(c) for c in cells) + " |")
    lines.append("")
    return lines


def attribution_table(runs: Sequence[SubjectRun], method: str = "bo") -> list[str]:
    """Outlier subjects that lose more than one detection with BO (paper protocol).

    ``method="bo_pj"`` / ``"bo_gj"``: the same for BO and GSA minimizing Algorithm 2's / the
    guarded J. Proposed sets, before the proof's verdict.
    """
    gsa_method = "gsa" + method[2:]
    rows = []
    for r in runs:
        if r.profile != "outlier":
            continue
        lost_bo = lost_detections(r.default, r.report("paper", method))
        if lost_bo <= MAX_LOST:
            continue
        lost_gsa = lost_detections(r.default, r.report("paper", gsa_method))
        chain = r.chains[("paper", method)]
        tuned = []
        for p in r.selected:
            step = chain.steps[p]
            assert isinstance(step, TuningResult)
            gsa = chain.gsa_same_base[p]
            bx, by = step.pair_values
            gx, gy = gsa.pair_values
            tuned.append(
                f"{p.value}: BO ({bx:.1f}, {by:.1f}) J {step.best_j:.3f}, "
                f"GSA ({gx:.1f}, {gy:.1f}) J {gsa.best_j:.3f}; BO's verdict: "
                f"{verdict_word(step.proof)}"
            )
        cause = (
            "the J minimum loses them too (objective)"
            if lost_gsa > MAX_LOST
            else "BO stopped away from the J minimum (search)"
        )
        rows.append(
            f"| {r.exo} | {r.label} | {'; '.join(tuned)} | {lost_bo} | {lost_gsa} | {cause} |"
        )
    which = {
        "bo_pj": "Algorithm 2's J",
        "bo_gj": "the guarded J",
    }.get(method, "the default (strict) J")
    if not rows:
        return [
            f"**Who loses detections, and why** ({which}, paper protocol): no outlier "
            f"subject loses more than {MAX_LOST} detection with BO.",
            "",
        ]
    return [
        f"**Who loses detections, and why** ({which}, paper protocol; *GSA lost*: the "
        "same protocol with GSA instead of BO, which tells an objective problem from a "
        "search problem):",
        "",
        "| exo | subject | tuned pair: thresholds and J | BO lost | GSA lost | cause |",
        "|---" * 6 + "|",
        *rows,
        "",
    ]


def blind_spot_table(runs: Sequence[SubjectRun]) -> list[str]:
    """Outlier subjects, paper protocol: BO with the strict, the guarded and Algorithm 2's J."""
    chains = ("bo", "bo_gj", "bo_pj")
    lines = [
        "| exo | subject | tuned | affected pair: default → strict / guarded / paper J (%) | "
        "lost: strict / guarded / paper J | worst Δ: strict / guarded / paper J | "
        "lost with GSA: strict / guarded / paper J | BO's verdict: strict / guarded / paper J |",
        "|---" * 8 + "|",
    ]
    for r in runs:
        if r.profile != "outlier":
            continue
        cells = []
        b = affected_acc(r, "paper", "default")
        cells.append(
            f"{b:.0f} → " + " / ".join(f"{affected_acc(r, 'paper', m):.0f}" for m in chains)
        )
        lost = [lost_detections(r.default, r.report("paper", m)) for m in chains]
        cells.append(" / ".join(f"**{n}**" if n > MAX_LOST else str(n) for n in lost))
        worst = []
        for m in chains:
            d, t = worst_change(r.default, r.report("paper", m))
            worst.append(f"{d:+d} ({t.value})" if d < 0 else "0")
        cells.append(" / ".join(worst))
        cells.append(
            " / ".join(
                str(lost_detections(r.default, r.report("paper", "gsa" + m[2:]))) for m in chains
            )
        )
        cells.append(" / ".join(verdict_word(r.chains[("paper", m)].proof) for m in chains))
        tuned = ", ".join(p.value for p in r.selected) or "none"
        lines.append(f"| {r.exo} | {r.label} | {tuned} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def build_report(
    all_runs: list[SubjectRun],
    img: dict[str, str],
    heat: SubjectRun,
    seconds: float,
    quick: bool,
    seeds: Sequence[int],
) -> list[str]:
    runs = [r for r in all_runs if r.seed == SEED and r.profile in PROFILES]  # sections 1-5
    outliers = [r for r in runs if r.profile == "outlier"]
    typicals = [r for r in runs if r.profile == "typical"]
    n_t = len([r for r in typicals if r.exo == EXOS[0]])
    n_o = len([r for r in outliers if r.exo == EXOS[0]])
    evidence, verdicts16 = evidence_sections(all_runs, seeds)
    loto, verdicts_loto = loto_section([r.few for r in all_runs if r.few is not None])
    verdicts16 = verdicts16 | verdicts_loto
    lines = [
        "# Reproduction of the paper's tuning results on simulated cohorts",
        "",
        "Generated by `benchmarks/reproduce.py`"
        + (" **in `--quick` mode (smoke run, not the report)**" if quick else "")
        + f" on {dt.date.today().isoformat()} ({platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, BLAS limited to one thread); the whole run took "
        f"{seconds / 60:.1f} min. Do not edit by hand: rerun the script.",
        "",
        "Sections 1-5 reproduce the paper's tuning results (issue 3) on seed 0; sections 6-8 "
        "are the evidence that a proposal offered for signing is worth trusting (issue 16): "
        "two seeds, a light-seat cohort, subjects with only 2-3 labelled trials (proven by "
        "leave-one-trial-out) and new trials that neither tuning nor its proof has seen. "
        "Issue 16 in one line: "
        + "; ".join(f"{k}: {'PASS' if v else '**FAIL**'}" for k, v in verdicts16.items())
        + " (sections 6.5 and 8.4).",
        "",
        "## Setup",
        "",
        f"- **Cohorts**: per exoskeleton (ewalk, autonomyo) {n_t} typical + {n_o} outlier "
        f"simulated subjects, `simulate_cohort(n, seed={SEED}, exo_model=…, profile=…)` "
        f"(the cohorts of `docs/accuracy.md`), {N_TRIALS} protocol trials each; every trial "
        "holds each of the six transitions once. Default thresholds: paper Table I.",
        '- **Split** (the paper\'s "2 transitions for training and 3 for evaluation"): '
        "training on trials 1-2 (the trials of the pair's first 2 transitions, "
        "`split_trials`), evaluation on trials 3-5. Every accuracy below is on the "
        "evaluation trials, i.e. on 3 transitions per subject and transition type, so a "
        "subject's accuracy per transition is 0, 33, 67 or 100 %.",
        '- **Paper protocol** (columns SBA, BO): the paper "applied BO to subjects and '
        'transitions with poor performance". Here a pair is tuned when the default '
        "thresholds miss at least one of its transitions on the *training* trials (the "
        "evaluation trials are not looked at); the selected pairs are tuned one after "
        "another in the order W-S/S-W, W-SA/SA-W, W-SD/SD-W by `tune_pairs`, each step "
        "starting from the set so far. No typical subject has a pair selected, so their "
        "paper-protocol columns equal the defaults.",
        "- **All pairs** (columns *SBA all*, *BO all*): every pair of every subject tuned the "
        "same way (what `exotune tune --pair all` does), to show what tuning does to pairs "
        "that already work.",
        "- **Methods**: SBA (eq. 5: the packaged population's thresholds TH_tr, trained on the "
        "same simulated typical cohort as its ICF statistics ICF_tr (Table I for W-S/S-W, "
        "which that cohort cannot train), scaled by the subject's ICF mean ± std at its "
        "labelled transitions over ICF_tr; then exotune's margin step, `core/tuning/"
        "sba_margin.py`: a value that keeps less than a quarter of the gap between the "
        "subject's own transition and steady-state ICFs (Ω's border where it has none) moves "
        "to the gap's centre, and a gap narrower than twice 1° (2 deg/s for ICF-3) refuses "
        "the pair); BO "
        f"({BO_ITERATIONS} iterations, seed {BO_SEED}, warm start at the current thresholds "
        "and the SBA estimate where it exists); GSA (full grid); GSA also on every BO step "
        "from the same starting thresholds, for the J comparison of section 3.",
        '- **Objective**: BO and GSA minimize exotune\'s default J, `objective="strict"` '
        "(`exotune.core.tuning.objective`), which **departs from the paper's Algorithm 2** "
        "twice. The guard: C2 is charged wherever the ground truth is a labelled mode other "
        "than the pair's class1 and the FSM output differs from it, from the first sample "
        "on, instead of only where the ground truth is walk after the first class1 sample. "
        "The switch cost: every false FSM switch (one that matches no ground-truth "
        "transition within its accuracy window) costs as much as 1 s of the class1 mode "
        "missed (C1 · f_s · 1 s). C1, C2 and the regularization are the paper's. All "
        "results below use the strict J unless marked *guarded J* (the guard without the "
        'switch cost, `objective="guarded"`, the default before issue 16) or *paper J* '
        '(`objective="paper"`, Algorithm 2 exactly): for the outlier cohorts under the '
        "paper protocol, BO and GSA were also run with those, to show why (section 4).",
        "- **Robust choice** (exotune, not in the paper): J is piecewise constant, so its "
        "minimum is often a plateau, and the point a search returns tends to lie on its "
        "edge, next to one of the subject's ICF values. BO's and GSA's proposal is moved to "
        "the centre of J's near-optimal region (within 1 % of the minimum on a fine grid); "
        "section 6.4 compares the two points.",
        "- **Do no harm** (exotune, not in the paper): whatever J says, `tune` never "
        "proposes a pair that, on the *training* trials, loses a detection the current "
        "thresholds make, adds a false switch or adds time in a wrong mode; it takes the "
        "lowest-J evaluated point that does no harm, or keeps the current thresholds (the "
        "result's notes say so). The rule applies to every method and objective.",
        "- **Proof** (exotune, not in the paper): every proposal is judged on trials it did "
        "not train on — here the evaluation trials 3-5 — and *offered* for signing only "
        "when there it loses no detection, adds no false switch or wrong-mode time and "
        "changes something (`TuningResult.proof`, `core.verdict`). In a run of several "
        "pairs, a pair not offered is not chained into the set, and the set has its own "
        "verdict. Sections 1-5 show the *proposed* thresholds (what `tune` returns, "
        "offered or not) with the verdict beside them; section 6 shows what is offered.",
        "- **Simulated data, not the paper's subjects**: the simulator is calibrated on "
        "public normative gait data; typical subjects are at 100 % with the default "
        "thresholds by construction, outlier subjects have one pair clearly off "
        "(`docs/accuracy.md`).",
        "",
    ]

    # 1. accuracy tables --------------------------------------------------------------
    lines += [
        "## 1. Accuracy per transition: default vs SBA vs BO",
        "",
        "The paper (section IV-B; real subjects, 10 repetitions of each transition per "
        "subject), quoted (LaTeX `\\%` written as %, figure references as [ref]):",
        "",
        f"> {PAPER_MEDIAN_QUOTE}",
        ">",
        f"> {PAPER_TUNING_QUOTE}",
        "",
        "The paper's post-tuning numbers are read as cohort means (its Fig. 9 shows mean "
        "accuracies); it states no post-tuning medians and no W-SA numbers after tuning "
        '("not stated"); for autonomyo "SBA showed no improvement" is entered as SBA = '
        "default. Its cohorts mix typical and outlying subjects; ours are split, and the "
        "mean over all 20 subjects of one exoskeleton is the average of the typical and "
        "outlier columns.",
        "",
    ]
    for exo in EXOS:
        lines += mean_median_tables(runs, exo)
    failures = [
        (r, p, msg)
        for r in runs
        for p, msg in r.chains[("all", "sba")].steps.items()
        if isinstance(msg, str)
    ]
    paper_failures = [(r, p) for r, p, _ in failures if p in r.selected]
    lines += [
        "**SBA not applicable**: where eq. 5 cannot give thresholds in Ω, `tune` raises "
        "`PairNotTunable` and `tune_pairs` skips the pair, leaving it at its current "
        "thresholds, i.e. counted as unchanged (default) in the SBA columns. Paper protocol: "
        f"{len(paper_failures)} of {sum(len(r.selected) for r in runs)} tuned subject-pairs "
        f"({len({(r.exo, r.profile, r.code) for r, _ in paper_failures})} subjects); all "
        f"pairs: {len(failures)} of {len(runs) * len(Pair)} subject-pairs "
        f"({len({(r.exo, r.profile, r.code) for r, _, _ in failures})} subjects).",
        "",
    ]
    if failures:
        reasons: dict[str, int] = {}
        for _, _, msg in failures:
            reasons[sba_reason(msg)] = reasons.get(sba_reason(msg), 0) + 1
        lines += [
            "Reasons (all pairs): "
            + ", ".join(f"{k}: {v}" for k, v in sorted(reasons.items()))
            + ".",
            "",
            "| exo | cohort | subject | pair | in paper protocol | reason | message |",
            "|---" * 7 + "|",
        ]
        for r, p, msg in failures:
            lines.append(
                f"| {r.exo} | {r.profile} | {r.label} | {p.value} | "
                f"{'yes' if p in r.selected else 'no'} | "
                f"{sba_reason(msg)} | {msg} |"
            )
        lines.append("")
    lines += overall_table(runs)
    lines += [
        f"![per-transition accuracy, outlier cohorts]({img['accuracy']})",
        "",
        "Above: outlier cohorts, mean per-subject accuracy per transition of the proposed "
        'sets; the last (red, dotted) bar is BO on Algorithm 2\'s J (`objective="paper"`, '
        "paper protocol), every other bar uses the default strict J.",
        "",
    ]

    # 2. per-subject -------------------------------------------------------------------
    lines += [
        "## 2. Per-subject changes with BO (strict J)",
        "",
        "Each pair's accuracy (its two transitions pooled: 6 evaluation transitions) as "
        "*default → BO paper protocol / BO all pairs*; changed cells in bold. *Worst Δ*: the "
        "most negative change in correct detections of one transition type (of 3); *net Δ*: "
        "change in correct detections over all 18 evaluation transitions; *lost*: evaluation "
        "transitions detected with the default thresholds and missed after BO. Columns "
        "without *(all)* are the paper protocol. *Verdict*: the proof's verdict on the "
        "proposed set (offered, or not and why; — where nothing was tuned).",
        "",
    ]
    for exo in EXOS:
        for profile in PROFILES:
            lines += subject_table(runs, exo, profile)
    for variant, title in (("paper", "paper protocol"), ("all", "all pairs")):
        drops = [
            (
                worst_change(r.default, r.report(variant, "bo")),
                lost_detections(r.default, r.report(variant, "bo")),
                r,
            )  # noqa: E501
            for r in runs
        ]
        (d, t), _, r = min(drops, key=lambda x: x[0][0])
        n_lost = sum(1 for _, n, _ in drops if n > MAX_LOST)
        if d < 0:
            lines.append(
                f"- Largest drop, {title}: {r.exo} {r.profile} {r.label}, {t.value} {d:+d} of 3; "
                f"{n_lost} of {len(runs)} subjects lose more than {MAX_LOST} detection."
            )
        else:
            lines.append(f"- {title}: no transition type of any subject loses a detection.")
    lines.append("")

    # 3. BO vs GSA ------------------------------------------------------------------------
    lines += [
        "## 3. BO vs GSA on the outlier subjects' affected pair",
        "",
        "Affected pair: `low_stair_flexion`/`misaligned` → W-SA/SA-W, `small_step_descent` → "
        "W-SD/SD-W, `slow_sit` → W-S/S-W (paper protocol; the affected pair is the one "
        "selected from the training trials). Both searches minimize the same (strict) J on "
        "trials 1-2 from the same starting thresholds. *BO min J*: the lowest J among BO's "
        "30 samples; *GSA min J*: the grid minimum; *proposal J*: J at the robust centre "
        "each proposes instead (within 1 % of the lower of the two minima and the fine "
        "grid's). Wall times are `TuningResult.seconds` (objective build + search + the "
        "robust centre's fine grid + the do-no-harm check), measured in this run.",
        "",
        "| exo | subject | pair | BO min J | GSA min J | BO/GSA | ≤ 1.05 | proposal J: BO / "
        "GSA | BO evals | GSA evals | BO s | GSA s | GSA/BO time |",
        "|---" * 13 + "|",
    ]
    time_ratios = []
    for r in outliers:
        found = r.bo_pair("paper", r.affected) if r.affected else None
        if found is None:
            lines.append(f"| {r.exo} | {r.label} | not tuned | | | | | | | | | | |")
            continue
        bo, gsa = found
        ratio = j_ratio(bo, gsa)
        time_ratios.append(gsa.seconds / bo.seconds)
        lines.append(
            f"| {r.exo} | {r.label} | {bo.pair.value} | {search_min_j(bo):.4f} | "
            f"{search_min_j(gsa):.4f} | "
            f"{ratio:.3f} | {'yes' if ratio <= 1 + J_TOLERANCE else '**no**'} | "
            f"{bo.best_j:.4f} / {gsa.best_j:.4f} | {bo.evaluations} | {gsa.evaluations} | "
            f"{bo.seconds:.2f} | {gsa.seconds:.4f} | "
            f"{gsa.seconds / bo.seconds:.4f} |"
        )
    steps = [found for r in runs for p in Pair if (found := r.bo_pair("all", p)) is not None]
    all_within = sum(j_ratio(bo, gsa) <= 1 + J_TOLERANCE for bo, gsa in steps)
    bo_s = [bo.seconds for bo, _ in steps]
    gsa_s = [gsa.seconds for _, gsa in steps]
    grid_sizes = ", ".join(f"{p.value} {len(grid_axis(p)) ** 2}" for p in Pair)
    mean_ratio = statistics.fmean(time_ratios) if time_ratios else math.nan
    lines += [
        "",
        "The paper (sections IV-C and V-D; [ref] is a figure reference, [...] an omission):",
        "",
        *[f"> {q}\n>" for q in PAPER_GSA_QUOTES[:-1]],
        f"> {PAPER_GSA_QUOTES[-1]}",
        "",
        f"- **Objective evaluations**: BO {BO_ITERATIONS} vs GSA's grid ({grid_sizes}; Ω of "
        "paper section II-E in 2.5° steps, 10 deg/s for W-S/S-W, both ends included). "
        "Paper: 30 vs 100 for its W-SD/SD-W example (our W-SD/SD-W grid, [0, 25] in 2.5° "
        "steps with both ends, has 121 points).",
        f"- **Wall time GSA/BO**: mean {mean_ratio:.4f} on the affected pairs, i.e. GSA is "
        f"about {1 / mean_ratio:.0f}× *faster* than BO here (all {len(steps)} BO steps of the "
        f"all-pairs runs: BO mean {statistics.fmean(bo_s):.2f} s, GSA mean "
        f"{statistics.fmean(gsa_s) * 1e3:.1f} ms). Paper: GSA about 4× *slower* than BO, BO "
        "about 2 minutes. Why: our J is event-based — the detectors do not depend on the "
        "thresholds, so one evaluation only replays the FSM over the subject's events and "
        "costs microseconds (`docs/benchmarks.md`); GSA's 121-225 evaluations and the "
        "robust centre's fine grid (10 201-58 081 points, the same for both methods) cost "
        "milliseconds, while BO pays for 30 GP fits and acquisition optimizations. The "
        "paper evaluated J by replaying the recordings sample by sample, so there each "
        "evaluation was expensive and the number of evaluations set the time (30 vs 100+ "
        "gives roughly their 4×). With a J this cheap, full GSA is the better offline tool; "
        "BO pays off when each J costs a real trial (human-in-the-loop tuning across live "
        "trials).",
        f"- Over all {len(steps)} BO steps of the all-pairs runs, BO's lowest sampled J is "
        f"within 5 % of the grid minimum (or below it) in {all_within} "
        f"({100 * all_within / max(len(steps), 1):.0f} %).",
        "",
        f"![BO vs GSA landscape]({img['landscape']})",
        "",
        f"Above: {heat.exo} {heat.code} ({heat.kind}), pair "
        f"{heat.affected.value if heat.affected else '?'}, the analogue of the paper's Fig. 10 "
        "(eWalk S5, W-SD/SD-W). Left: J on the GSA grid with BO's 30 samples in order, "
        "BO's best sample, GSA's grid minimum and the robust centre BO proposes instead; "
        "right: BO's GP surrogate mean after the 30 samples (`surrogate_grid`). Below: BO "
        "convergence, best J so far divided by each subject's GSA minimum (dashed: the grid "
        "minimum; below 1: BO found a point between grid nodes with a lower J).",
        "",
        f"![BO convergence]({img['convergence']})",
        "",
    ]

    # 4. acceptance ------------------------------------------------------------------------
    paper_lines, paper_ok = acceptance(runs, "paper")
    all_lines, all_ok = acceptance(runs, "all")
    gj_lines, gj_ok = acceptance(runs, "paper", "bo_gj")
    pj_lines, pj_ok = acceptance(runs, "paper", "bo_pj")
    lines += [
        "## 4. Acceptance (issue 3)",
        "",
        "On the outlier cohorts (each exoskeleton separately; the affected pair pooled over "
        "its two transitions on trials 3-5, averaged over subjects), for the *proposed* "
        "sets (offered or not; section 6 judges what is offered). The acceptance "
        "verdicts are those of exotune's default objective (strict J); the guarded-J and "
        "paper-J rows are the evidence for its departures from Algorithm 2.",
        "",
        "- **Paper protocol** (tune the pairs that fail on the training trials; strict J):",
        *paper_lines,
        "- **All pairs tuned** (strict J):",
        *all_lines,
        '- **Paper protocol, guarded J** (`objective="guarded"`; criterion 3 compares with '
        "GSA on the same J):",
        *gj_lines,
        '- **Paper protocol, paper J** (`objective="paper"`, Algorithm 2 exactly; '
        "criterion 3 compares with GSA on the same J):",
        *pj_lines,
    ]
    sba_rows = []
    for exo in EXOS:
        group = cohort(runs, exo, "outlier")
        before = statistics.fmean(affected_acc(r, "paper", "default") for r in group)
        sba = statistics.fmean(affected_acc(r, "paper", "sba") for r in group)
        bo = statistics.fmean(affected_acc(r, "paper", "bo") for r in group)
        na = sum(
            1
            for r in group
            if r.affected and isinstance(r.chains[("paper", "sba")].steps.get(r.affected), str)
        )
        lost = [lost_detections(r.default, r.report("paper", "sba")) for r in group]
        sba_rows.append(
            f"  - {exo}: affected pair {before:.1f} % → SBA {sba:.1f} % (BO {bo:.1f} %); "
            f"SBA not applicable to the affected pair of {na} of {len(group)} subjects; lost "
            f"detections per subject at most {max(lost)}."
        )
    lines += ["- **SBA's effect** (reported, no threshold; paper protocol):", *sba_rows, ""]
    lines += [
        "**Strict vs guarded vs paper J, side by side** (outlier subjects, paper protocol, "
        "BO, proposed sets; *lost*: evaluation detections of any of the six transitions "
        "lost against the defaults, bold where > 1; *lost with GSA*: the same with GSA "
        "instead of BO; *verdict*: whether the proof offers BO's proposal):",
        "",
        *blind_spot_table(runs),
    ]
    lines += attribution_table(runs, "bo")
    lines += attribution_table(runs, "bo_gj")
    lines += attribution_table(runs, "bo_pj")
    summary = {
        "paper protocol": paper_ok,
        "all pairs": all_ok,
        "paper protocol, guarded J": gj_ok,
        "paper protocol, paper J": pj_ok,
    }
    names = ("gain ≥ 20 points", "no drop > 1 transition", "BO J within 5 % of GSA")
    for title, ok in summary.items():
        verdict = [
            f"{name}: "
            + ", ".join(
                f"{exo} {'PASS' if ok[3 * i + k] else 'FAIL'}" for i, exo in enumerate(EXOS)
            )
            for k, name in enumerate(names)
        ]
        lines.append(f"**Summary, {title}**: " + "; ".join(verdict) + ".")
        lines.append("")

    # 5. differences ------------------------------------------------------------------------
    lines += differences(runs, bo_s, summary, names)
    lines.append("")
    lines += evidence
    lines += loto
    return lines


def losers_of(outliers: Sequence[SubjectRun], method: str) -> list[SubjectRun]:
    """Outlier subjects whose proposed set (paper protocol) loses more than one detection."""
    return [r for r in outliers if lost_detections(r.default, r.report("paper", method)) > MAX_LOST]


def named(runs: Sequence[SubjectRun], method: str) -> str:
    return ", ".join(
        f"{r.exo} {r.label} {lost_detections(r.default, r.report('paper', method))}" for r in runs
    )


def objective_bullet(runs: Sequence[SubjectRun]) -> str:
    """Section 5: why the default J departs from Algorithm 2, with this run's evidence."""
    outliers = [r for r in runs if r.profile == "outlier"]
    typicals = [r for r in runs if r.profile == "typical"]
    js = (("strict", ""), ("guarded", "_gj"), ("paper", "_pj"))
    lost = {(j, m): losers_of(outliers, m + suffix) for j, suffix in js for m in ("bo", "gsa")}
    offered = {
        j: sum(
            bool(r.chains[("paper", "bo" + suffix)].proof)
            and r.chains[("paper", "bo" + suffix)].proof.offered  # type: ignore[union-attr]
            for r in outliers
        )
        for j, suffix in js
    }
    gains = {
        exo: [
            statistics.fmean(
                affected_acc(r, "paper", "bo" + suffix) - affected_acc(r, "paper", "default")
                for r in cohort(runs, exo, "outlier")
            )
            for _, suffix in js
        ]
        for exo in EXOS
    }
    typical_broken = {
        m: [r for r in typicals if lost_detections(r.default, r.report("all", m)) > MAX_LOST]
        for m in ("bo", "gsa")
    }
    evidence = "; ".join(
        f"{j} J: BO {len(lost[(j, 'bo')])}"
        + (f" ({named(lost[(j, 'bo')], 'bo' + suffix)})" if lost[(j, "bo")] else "")
        + f", GSA {len(lost[(j, 'gsa')])}"
        + (f" ({named(lost[(j, 'gsa')], 'gsa' + suffix)})" if lost[(j, "gsa")] else "")
        for j, suffix in js
    )
    return (
        "- **exotune's default objective departs from Algorithm 2** (criterion 2). "
        "Algorithm 2's J of a pair counts only samples where the ground truth is the pair's "
        "class1 (C1) or walk *after* the first class1 sample (C2). Leaving walk for class1 "
        "before the first class1 label, or staying in class1 while the ground truth is "
        "another mode, costs nothing, and neither do the other pairs' missed transitions. "
        "Low W-SA/SA-W or W-SD thresholds make the FSM enter class1 early — it is already "
        "there when the label arrives, so J drops a little — and an FSM that is not in walk "
        "misses the next transition of the protocol (sit, ascent, descent); the α = 2e-5 "
        'regularization is far too weak to stop it. The guard (`objective="guarded"`) '
        "charges C2 wherever the ground truth is a labelled mode other than class1 and the "
        "FSM output differs, from the first sample on, which takes that incentive away. The "
        'strict J (`objective="strict"`, the default since issue 16) adds a cost of 1 s of '
        "class1 wrong mode per false switch: the per-sample terms weigh a flicker (stair "
        "ascent → walk → stair ascent mid-stair) by its few samples, although the user "
        "feels two changes of assistance. Evidence from this run (outlier cohorts, paper "
        f"protocol, proposed sets), subjects of {len(outliers)} that lose more than "
        f"{MAX_LOST} evaluation detection: {evidence}. BO's proposals the proof offers: "
        + ", ".join(f"{j} J {offered[j]} of {len(outliers)}" for j, _ in js)
        + ". Mean gain on the affected pair, strict / guarded / paper J: "
        + "; ".join(
            f"{exo} " + " / ".join(f"{g:+.1f}" for g in gs) + " points" for exo, gs in gains.items()
        )
        + f". Under *all pairs* (strict J) {len(typical_broken['bo'])} of {len(typicals)} "
        f"typical subjects lose more than {MAX_LOST} detection with BO and "
        f'{len(typical_broken["gsa"])} with GSA. The paper tuned only "subjects and '
        'transitions with poor performance" and reports no such losses. Before the '
        "do-no-harm rule existed (same cohorts, an earlier run of this script on "
        "2026-12-14): with the paper J, 8 of 20 outlier subjects lost 2-7 evaluation "
        "detections with BO and 7 at the GSA minimum; with the guarded J, 4 of 20, all "
        "misaligned. "
        + (
            "In this run the three objectives lose and gain the same: the do-no-harm rule "
            "catches on the training trials what Algorithm 2's blind spot would have cost, "
            "and the proof the rest. "
            if len({len(lost[(j, m)]) for j, _ in js for m in ("bo",)}) == 1
            and len({offered[j] for j, _ in js}) == 1
            else ""
        )
        + "The strict J is the default for what these simulated cohorts rarely show: a "
        "proposal that detects every transition but flickers (docs/architecture.md 2.4: a "
        "real prosthesis user's false switches went 2 → 5 on unseen trials under the "
        "guarded J). Its cost here is for BO's own search: outside a narrow basin the "
        "strict J of a small-step-descent subject is flat, and BO's 30 samples can miss "
        "the basin (section 3; section 6.5 for how often and why the proposal is still at "
        "the minimum)."
    )


def differences(
    runs: Sequence[SubjectRun],
    bo_s: Sequence[float],
    summary: dict[str, list[bool]],
    names: Sequence[str],
) -> list[str]:
    """Section 5: where this reproduction differs from the paper, and why."""
    outliers = [r for r in runs if r.profile == "outlier"]
    misaligned = [r for r in outliers if r.kind == "misaligned"]
    mis_after = [affected_acc(r, "paper", "bo") for r in misaligned]
    mis_lost = [lost_detections(r.default, r.report("paper", "bo")) for r in misaligned]
    mis_gsa_lost = [lost_detections(r.default, r.report("paper", "gsa")) for r in misaligned]
    mapped = [r for r in misaligned if r.mapping is not None]
    mapping_offered = sum(
        bool(v and v.offered)
        for r in mapped
        for v in (r.mapping.fitted, r.mapping.preset)  # type: ignore[union-attr]
    )
    sba_lost = max(lost_detections(r.default, r.report("paper", "sba")) for r in outliers)
    overall_outlier = {
        exo: tuple(
            statistics.fmean(
                r.report("paper", m).overall().accuracy for r in cohort(runs, exo, "outlier")
            )
            for m in ("default", "sba", "bo")
        )
        for exo in EXOS
    }
    lines = [
        "## 5. Where we differ from the paper, and why",
        "",
        "- **Simulated, not real, subjects.** The paper's cohorts are 10 (eWalk) and 8 "
        "(autonomyo, 2 excluded) real subjects with 10 repetitions of each transition; ours "
        "are simulated with 3 evaluation repetitions per transition, so per-subject "
        "accuracies move in steps of 33 points and the levels are not comparable with the "
        "paper's, only the directions.",
        "- **Typical subjects are at 100 % by construction** (their ICFs are drawn inside the "
        "margins of Table I), so they cannot show a gain, and under the paper protocol "
        "nothing of theirs is tuned. The paper's real cohorts start lower (medians "
        "70-100 %) and mix both kinds, which is why the paper reports gains of 2-15 points "
        "on cohort means, while ours are concentrated on the outliers' affected pair and are "
        "large (each simulated outlier has exactly one pair at 0 %).",
        objective_bullet(runs),
        "- **Misaligned subjects are not fixed by threshold tuning.** Their measured angle is "
        "gain·θ + offset, which pushes stair-ascent swings through the THR band and produces "
        "false sit switches that pre-empt W-SA (`docs/accuracy.md`). BO (paper protocol, "
        f"strict J) brings their W-SA/SA-W pair to {', '.join(f'{a:.0f}' for a in mis_after)} % "
        f"and its proposals cost {', '.join(str(n) for n in mis_lost)} detections elsewhere "
        f"(GSA's: {', '.join(str(n) for n in mis_gsa_lost)}). The paper's remedy is the "
        "misalignment mapping (section II-D, `exotune.core.misalignment`), where the "
        "mapping, not BO, raised autonomyo's W-SD median from 70 % to 90 %. "
        + (
            f"Here, of {2 * len(mapped)} mapping proposals (the fitted weights and the Table "
            f"II preset) for the {len(mapped)} misaligned subjects of this seed, "
            f"{mapping_offered} {'is' if mapping_offered == 1 else 'are'} offered "
            "(section 7 says which, what each does and why)."
            if mapped
            else ""
        ),
        "- **SBA.** The paper found SBA helpful on eWalk and not on autonomyo. Here SBA is "
        "not applicable where eq. 5 leaves Ω (e.g. the misaligned subjects' inflated ICF-1) "
        "and otherwise scales the population's trained threshold by the subject's mean ± std "
        "of only 2 training transitions over the population's. Eq. 5 never looks at where "
        "the subject's own values lie, so exotune adds a margin step (not in the paper, "
        "`core/tuning/sba_margin.py`): a value within a quarter of the gap of the subject's "
        "own transition or steady-state ICFs (Ω's border where it has none) moves to the "
        "gap's centre. Without it, eq. 5's SD-W lay above the ICF-2 of some of the subject's "
        "own steady descent steps for most small-step-descent subjects (it would end stair "
        "descent mid-flight) and a slow-sit subject's S-W inside its own stand-up speeds "
        "(docs/architecture.md 2.5 has the before/after). "
        + (
            "Under the paper protocol it never costs other transitions"
            if sba_lost == 0
            else "Under the paper protocol it costs at most "
            f"{sba_lost} detection(s) of other transitions per subject"
        )
        + "; over all six transitions of the outlier cohorts: "
        + "; ".join(
            f"{exo} default {d:.1f} %, SBA {sb:.1f} %, BO {bo:.1f} %"
            for exo, (d, sb, bo) in overall_outlier.items()
        )
        + (
            ". So here SBA ends above BO overall, unlike the paper, where BO was at least as "
            "good as SBA on every transition it reports."
            if all(sb > bo for _, sb, bo in overall_outlier.values())
            else "."
        ),
        "- **Time.** Section 3: our GSA/BO time ratio is the inverse of the paper's because "
        "our J costs microseconds; "
        f"BO takes ~{statistics.fmean(bo_s):.1f} s instead of ~2 minutes.",
        "- **Evaluations.** Our grids have 121-225 points (both ends of Ω included) against "
        'the paper\'s "100"; BO uses 30 in both.',
    ]
    chain_of = {
        "paper protocol": ("paper", "bo"),
        "all pairs": ("all", "bo"),
        "paper protocol, guarded J": ("paper", "bo_gj"),
        "paper protocol, paper J": ("paper", "bo_pj"),
    }
    for title, ok in summary.items():
        title_losers = [
            r for r in outliers if lost_detections(r.default, r.report(*chain_of[title])) > MAX_LOST
        ]
        failed = [
            f"{name} ({exo})"
            for k, name in enumerate(names)
            for i, exo in enumerate(EXOS)
            if not ok[3 * i + k]
        ]
        if not failed:
            continue
        only_misaligned = bool(title_losers) and all(r.kind == "misaligned" for r in title_losers)
        lines.append(
            f"- **FAIL, {title}**: {', '.join(failed)}. The subjects that miss are named in "
            "section 4; "
            + (
                "the side-by-side table there shows the lost detections of each J."
                if title.endswith(" J")
                else "the per-subject rows of section 2 show which transitions"
                + (
                    "; every subject that loses more than one detection is a misaligned "
                    "subject, which threshold tuning cannot fix (above), and none of those "
                    "proposals is offered (section 6)."
                    if only_misaligned
                    else "."
                )
            )
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="2 typical + 4 outlier + 1 light-seat subjects"
    )
    parser.add_argument("--out", type=Path, help="markdown file (default docs/reproduction.md)")
    parser.add_argument("--img-dir", type=Path, help="plot directory (default docs/img)")
    args = parser.parse_args()
    if args.quick:
        tmp = Path(tempfile.gettempdir()) / "exotune-reproduction-quick"
        out = args.out or tmp / "reproduction.md"
        img_dir = args.img_dir or tmp / "img"
        n_typical, n_outlier, n_light = 2, 4, 1
    else:
        out = args.out or Path("docs/reproduction.md")
        img_dir = args.img_dir or Path("docs/img")
        n_typical = n_outlier = N_SUBJECTS
        n_light = N_LIGHT_SEAT

    start = time.perf_counter()
    with threadpool_limits(1, "blas"):
        all_runs = run_all(n_typical, n_outlier, n_light, SEEDS)
        runs = [r for r in all_runs if r.seed == SEED and r.profile in PROFILES]
        paths = {
            "accuracy": img_dir / "reproduction-accuracy.png",
            "landscape": img_dir / "reproduction-bo-vs-gsa.png",
            "convergence": img_dir / "reproduction-convergence.png",
        }
        plot_accuracy(runs, paths["accuracy"])
        candidates = [
            r
            for r in runs
            if r.profile == "outlier" and r.affected and r.bo_pair("paper", r.affected)
        ]
        heat = next(
            (r for r in candidates if r.exo == "ewalk" and r.kind == "small_step_descent"),
            candidates[0],
        )
        assert heat.affected is not None
        plot_landscape(heat, heat.affected, paths["landscape"])
        plot_convergence(runs, paths["convergence"])
    seconds = time.perf_counter() - start
    out.parent.mkdir(parents=True, exist_ok=True)
    img = {k: os.path.relpath(p, out.parent) for k, p in paths.items()}
    report = build_report(all_runs, img, heat, seconds, args.quick, SEEDS)
    out.write_text("\n".join(report), encoding="utf-8")
    log(f"wrote {out} ({seconds:.0f} s in all)")


if __name__ == "__main__":
    main()
