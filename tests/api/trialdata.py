"""Simulated trials for the API tests: chunk bodies (JSON and binary), CSV text, GT labels."""

from __future__ import annotations

import struct
from dataclasses import replace
from functools import cache
from typing import Any

import numpy as np

from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.core.types import UNLABELLED, Mode


@cache
def simulated() -> Trial:
    """One typical eWALK trial of subject SIM-001 with its six transitions."""
    cohort = simulate_cohort(1, seed=0, exo_model="ewalk", profile="typical", n_trials=1)
    return cohort[0][1][0].trial


def for_subject(trial: Trial, code: str) -> Trial:
    """The trial with its ``subject`` metadata set to ``code``."""
    return replace(trial, metadata=dict(trial.metadata) | {"subject": code})


def trial_csv(code: str, *, n: int | None = None) -> str:
    """The simulated trial (its first ``n`` samples) as a trial file of subject ``code``."""
    trial = for_subject(simulated(), code)
    if n is not None:
        trial = Trial(
            time_s=trial.time_s[:n],
            thigh_angle_deg=trial.thigh_angle_deg[:n],
            grf=trial.grf[:n],
            mode=None if trial.mode is None else trial.mode[:n],
            metadata=trial.metadata,
        )
    return format_trial(trial)


def bounds(n_samples: int, n_chunks: int) -> list[tuple[int, int]]:
    """``n_chunks`` contiguous (start, stop) slices covering ``n_samples``."""
    edges = np.linspace(0, n_samples, n_chunks + 1).astype(int)
    return list(zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True))


def json_chunk(trial: Trial, start: int, stop: int, **extra: Any) -> dict[str, Any]:
    """The JSON body of the samples ``start:stop`` of ``trial``."""
    return {
        "t0": float(trial.time_s[start]),
        "sample_rate_hz": trial.sample_rate_hz,
        "thigh_angle_deg": trial.thigh_angle_deg[start:stop].tolist(),
        "grf": trial.grf[start:stop].tolist(),
    } | extra


def binary_chunk(
    t0: float,
    sample_rate_hz: float,
    angle: Any,
    grf: Any,
    velocity: Any = None,
    fsm_codes: Any = None,
) -> bytes:
    """The compact binary body (magic EXO1, little-endian), as docs/api.md shows it."""
    n = len(angle)
    flags = (1 if velocity is not None else 0) | (2 if fsm_codes is not None else 0)
    body = struct.pack("<4sIddB", b"EXO1", n, t0, sample_rate_hz, flags)
    body += struct.pack(f"<{n}f", *angle) + struct.pack(f"<{n}f", *grf)
    if velocity is not None:
        body += struct.pack(f"<{n}f", *velocity)
    if fsm_codes is not None:
        body += struct.pack(f"<{n}b", *fsm_codes)
    return body


def gt_labels(trial: Trial) -> list[dict[str, Any]]:
    """One label body per change of the ground-truth mode (the first one included)."""
    assert trial.mode is not None
    out, previous = [], UNLABELLED
    for index in np.flatnonzero(trial.mode != UNLABELLED):
        code = int(trial.mode[index])
        if code != previous:
            out.append(
                {
                    "t_s": float(trial.time_s[index]) + 0.25,
                    "latency_correction_s": 0.25,
                    "mode": Mode.from_code(code).value,
                    "client_id": f"gt-{len(out)}",
                }
            )
            previous = code
    return out
