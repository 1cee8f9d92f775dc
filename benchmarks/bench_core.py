"""Benchmark: event extraction + FSM replay of a 5-minute 100 Hz trial (target ≥ 5 M samples/s),
and reading/writing the exotune trial CSV of that trial.

Run with ``make bench`` (or ``.venv/bin/python benchmarks/bench_core.py``). Prints a table;
the results with the machine they ran on go into docs/benchmarks.md. Timings are the best of
several repeats (``time.perf_counter``), on one core (numpy/scipy are single-threaded here).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial

import numpy as np

from exotune.core.events import detect_events
from exotune.core.fsm import OnlineRecognizer, replay
from exotune.core.sim import draw_subject, simulate_trial
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial, parse_trial
from exotune.core.types import DetectorConfig, ThresholdSet
from machine import cpu_model


def five_minute_trial(sample_rate_hz: float, seed: int = 0) -> Trial:
    """Concatenate simulated protocol trials of one subject into ≥ 5 minutes."""
    rng = np.random.default_rng(seed)
    subject = draw_subject(rng, code="SIM-BENCH", exo_model="ewalk", profile="typical")
    parts: list[Trial] = []
    total = 0.0
    while total < 300.0:
        part = simulate_trial(subject, rng, sample_rate_hz=sample_rate_hz).trial
        parts.append(part)
        total += part.duration_s + 1.0 / sample_rate_hz
    n = [len(p) for p in parts]
    time_s = np.arange(sum(n)) / sample_rate_hz
    keep = time_s < 300.0
    cat = {
        name: np.concatenate([getattr(p, name) for p in parts])[keep]
        for name in ("thigh_angle_deg", "grf", "mode")
    }
    return Trial(
        time_s[keep],
        cat["thigh_angle_deg"],
        cat["grf"],
        mode=cat["mode"].astype(np.int8),
        metadata={"sample_rate_hz": str(sample_rate_hz), "source": "simulated"},
        name="bench-5min",
    )


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time of ``repeats`` calls, in seconds."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return float(best)


def run_online(thresholds: ThresholdSet, trial: Trial, m: int) -> None:
    """Feed the first ``m`` samples one by one to the device-side recognizer."""
    rec = OnlineRecognizer(thresholds, trial.sample_rate_hz)
    for k in range(m):
        rec.step(trial.time_s[k], trial.thigh_angle_deg[k], trial.grf[k])


def row(name: str, n: int, seconds: float) -> None:
    """Print one result line."""
    print(f"{name:<44}{n:>10}{seconds:>12.5f}{n / seconds / 1e6:>14.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    thresholds = ThresholdSet.default("ewalk")
    print(
        f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )
    print(f"{'case':<44}{'samples':>10}{'seconds':>12}{'M samples/s':>14}")
    for rate in (100.0, 500.0):
        trial = five_minute_trial(rate)
        n = len(trial)
        events = detect_events(trial, thresholds.thr_band_deg, thresholds.detector)
        cases: list[tuple[str, Callable[[], object]]] = [
            ("detect events", lambda t=trial: detect_events(t, thresholds.thr_band_deg)),
            ("FSM replay (events → timeline)", lambda e=events: replay(e, thresholds)),
            (
                "detect + replay (the target)",
                lambda t=trial: replay(detect_events(t, thresholds.thr_band_deg), thresholds),
            ),
        ]
        for name, fn in cases:
            seconds = best_of(fn, args.repeats)
            row(f"{name} @ {rate:g} Hz", n, seconds)
        text = format_trial(trial)
        repeats = max(1, args.repeats // 4)
        row(f"write trial CSV @ {rate:g} Hz", n, best_of(partial(format_trial, trial), repeats))
        row(f"read trial CSV @ {rate:g} Hz", n, best_of(partial(parse_trial, text), repeats))
        # The online twin, for comparison (the device runs it one sample at a time).
        online_th = replace(thresholds, detector=DetectorConfig(grf_reference=events.grf_reference))
        m = min(n, 6000)
        seconds = best_of(partial(run_online, online_th, trial, m), 3)
        row(f"online step() @ {rate:g} Hz", m, seconds)


if __name__ == "__main__":
    main()
