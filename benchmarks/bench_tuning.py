"""Speed of the tuning engine on one simulated 5-trial subject (targets from issue 3).

    .venv/bin/python benchmarks/bench_tuning.py [--seed 1] [--bo-runs 3]

Measures: the event-based objective against the literal per-sample oracle
(Algorithm 2, tests/oracle.py), µs per J evaluation,
the full GSA grid of each pair, and BO with 30 iterations — the latter with the
process's default BLAS threads and with BLAS limited to one thread (GP fits on
≤ 30 points gain nothing from threads and lose a lot on a busy 2-core machine).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

from threadpoolctl import threadpool_info, threadpool_limits

from exotune.core.pipeline import ProcessedTrial, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.tuning import Objective, grid_axis, grid_search, tune
from exotune.core.types import Pair, ThresholdSet

# the oracle lives with the tests, as the issue asks
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from oracle import oracle_j  # noqa: E402

N_EVAL = 2000  # J evaluations per timing of the event-based objective


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """Shortest wall time of ``repeats`` calls (s)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def subject(seed: int) -> tuple[ThresholdSet, list[ProcessedTrial], str]:
    base = ThresholdSet.default("ewalk")
    cohort = simulate_cohort(4, seed=seed, exo_model="ewalk", profile="outlier")
    for params, trials in cohort:
        if params.outlier_kind == "small_step_descent":
            return base, [process_trial(s.trial, base) for s in trials], params.code
    params, trials = cohort[0]
    return base, [process_trial(s.trial, base) for s in trials], params.code


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1, help="cohort seed")
    parser.add_argument("--bo-runs", type=int, default=3, help="BO runs per setting (best of)")
    args = parser.parse_args()

    base, trials, code = subject(args.seed)
    samples = sum(len(p.trial) for p in trials)
    events = sum(len(p.events) for p in trials)
    blas = ", ".join(f"{i['internal_api']}×{i['num_threads']}" for i in threadpool_info())
    print(
        f"# exotune tuning benchmark — {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}, BLAS {blas}"
    )
    print(
        f"# subject {code} (simulated, seed {args.seed}): {len(trials)} trials, "
        f"{samples} samples, {events} events\n"
    )
    rows: list[tuple[str, str, str]] = []

    for pair in Pair:
        go, back = pair.transitions
        point = (base[go], base[back])
        build_s = best_of(lambda pair=pair: Objective(trials, pair, base), 5)
        objective = Objective(trials, pair, base)
        event_s = best_of(lambda o=objective, x=point: [o(x) for _ in range(N_EVAL)], 3) / N_EVAL
        thresholds = base.with_values({go: point[0], back: point[1]})
        oracle_s = best_of(lambda pair=pair, th=thresholds: oracle_j(trials, pair, th), 3)
        agree = abs(objective(point) - oracle_j(trials, pair, thresholds))
        rows.append((f"{pair.value}: build objective (5 trials)", f"{build_s * 1e3:.2f} ms", ""))
        rows.append(
            (f"{pair.value}: J per evaluation (5 trials)", f"{event_s * 1e6:.1f} µs", "< 100 µs")
        )
        rows.append((f"{pair.value}: oracle per evaluation", f"{oracle_s * 1e3:.1f} ms", ""))
        rows.append(
            (
                f"{pair.value}: speed-up vs oracle (|ΔJ| = {agree:.1e})",
                f"{oracle_s / event_s:,.0f}×",
                "≥ 200×",
            )
        )
        grid_s = best_of(lambda o=objective, p=pair, x=point: grid_search(o, p, x), 5)
        n_grid = len(grid_axis(pair)) ** 2
        rows.append(
            (
                f"{pair.value}: GSA full grid, {n_grid} points (5 trials)",
                f"{grid_s * 1e3:.1f} ms",
                "< 0.5 s",
            )
        )

    pair = Pair.STAIR_DESCENT
    gsa = tune("gsa", pair, trials, base)
    rows.append(
        (f"{pair.value}: tune('gsa') search, default split", f"{gsa.seconds:.3f} s", "< 0.5 s")
    )
    for label, limit in (("default BLAS threads", None), ("BLAS limited to 1 thread", 1)):
        times, best_js = [], []
        for _ in range(args.bo_runs):
            with threadpool_limits(limits=limit, user_api="blas"):
                result = tune("bo", pair, trials, base, seed=0)
            times.append(result.seconds)
            best_js.append(result.best_j)
        rows.append(
            (f"{pair.value}: tune('bo') 30 iterations, {label}", f"{min(times):.2f} s", "< 5 s")
        )
    rows.append(
        (
            f"{pair.value}: best J, BO / GSA",
            f"{best_js[-1]:.4f} / {gsa.best_j:.4f}",
            "BO ≤ 1.05 × GSA",
        )
    )
    rows.append(
        (f"{pair.value}: J evaluations, BO / GSA", f"{result.evaluations} / {gsa.evaluations}", "")
    )

    width = max(len(r[0]) for r in rows)
    print(f"| {'measurement':<{width}} | {'result':>16} | {'target':<15} |")
    print(f"|{'-' * (width + 2)}|{'-' * 18}|{'-' * 17}|")
    for name, value, target in rows:
        print(f"| {name:<{width}} | {value:>16} | {target:<15} |")


if __name__ == "__main__":
    main()
