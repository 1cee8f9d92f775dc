"""Where the device's samples come from: the sensor driver plugs in here.

A :class:`SampleSource` yields samples (device time, θ, GRF, optionally θ̇) at its sample
rate and knows the GRF calibration of its force sensor (the loaded level the heel-strike
detector's fractions refer to). On the exoskeleton the sensor driver is a SampleSource;
``exotune device run --source py:MODULE:FACTORY`` loads one without changing exotune.
This module has the ones that need no hardware: nothing (:class:`NoSource`), trials
replayed from files or simulated (:class:`TrialSource`, :func:`simulated_source`).
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..core.events import grf_reference_level
from ..core.sim import SubjectParams, draw_cohort, draw_subject, simulate_trial
from ..core.trial import Trial
from ..core.types import DetectorConfig


@dataclass(frozen=True, slots=True)
class Sample:
    """One sample: device-clock time (UNIX s), thigh angle, GRF and, if measured, θ̇."""

    local_time_s: float
    thigh_angle_deg: float
    grf: float
    thigh_velocity_deg_s: float | None = None


class SampleSource(Protocol):
    """A stream of samples at a fixed rate (the sensor driver implements this)."""

    @property
    def sample_rate_hz(self) -> float:
        """Samples per second."""
        ...

    @property
    def grf_reference(self) -> float | None:
        """The GRF calibration (loaded level, sensor units), or None if unknown."""
        ...

    def samples(self, stop: threading.Event) -> Iterator[Sample]:
        """Yield samples until ``stop`` is set or the source ends (a sensor never ends)."""
        ...


class NoSource:
    """No sensor: the client follows the twin and reports, the FSM gets no samples."""

    sample_rate_hz = 100.0
    grf_reference: float | None = None

    def samples(self, stop: threading.Event) -> Iterator[Sample]:
        """Yield nothing; return when ``stop`` is set."""
        stop.wait()
        yield from ()


class TrialSource:
    """Trials (from files or the simulator) played back to back as a sensor would stream them.

    Sample times are the device clock: ``start + trial time`` (plus ``gap_s`` between
    trials). With ``realtime`` each sample is yielded when the device clock reaches its
    time; otherwise as fast as the consumer takes them (the clock is then virtual).
    ``on_trial(index, trial)`` is called as each trial begins.
    """

    def __init__(
        self,
        trials: Iterable[Trial],
        *,
        sample_rate_hz: float,
        grf_reference: float | None,
        realtime: bool = False,
        local_clock: Callable[[], float] = time.time,
        gap_s: float = 1.0,
        on_trial: Callable[[int, Trial], object] | None = None,
        with_velocity: bool = True,
    ) -> None:
        self._trials = trials
        self.sample_rate_hz = sample_rate_hz
        self.grf_reference = grf_reference
        self.realtime = realtime
        self.local_clock = local_clock
        self.gap_s = gap_s
        self.on_trial = on_trial
        self.with_velocity = with_velocity

    def samples(self, stop: threading.Event) -> Iterator[Sample]:
        """Yield the samples of every trial, in order, until ``stop`` is set."""
        start = self.local_clock()
        for index, trial in enumerate(self._trials):
            if stop.is_set():
                return
            if trial.sample_rate_hz != self.sample_rate_hz:
                raise ValueError(
                    f"{trial.name}: {trial.sample_rate_hz:g} Hz, but the source runs at "
                    f"{self.sample_rate_hz:g} Hz"
                )
            if self.on_trial is not None:
                self.on_trial(index, trial)
            base = start - float(trial.time_s[0])
            velocity = trial.thigh_velocity_deg_s if self.with_velocity else None
            for k in range(len(trial)):
                at = base + float(trial.time_s[k])
                if self.realtime:
                    wait = at - self.local_clock()
                    if wait > 0 and stop.wait(wait):
                        return
                elif k % 256 == 0 and stop.is_set():
                    return
                yield Sample(
                    at,
                    float(trial.thigh_angle_deg[k]),
                    float(trial.grf[k]),
                    None if velocity is None else float(velocity[k]),
                )
            start = base + float(trial.time_s[-1]) + self.gap_s
            if self.realtime and stop.wait(max(start - self.local_clock(), 0.0)):
                return


#: The codes ``simulate_cohort`` gives its subjects: SIM-001, SIM-002, …
_COHORT_CODE = re.compile(r"SIM-(\d{3})")
#: The largest cohort ``exotune simulate`` writes (its ``--subjects`` bound).
MAX_COHORT_SUBJECTS = 500


def cohort_subject(
    code: str, *, seed: int, exo_model: str, profile: str = "mixed"
) -> tuple[SubjectParams, int]:
    """Subject ``code`` of the cohort ``simulate_cohort(…, seed=seed, profile=profile)`` makes.

    The same person as ``exotune simulate --seed SEED --profile PROFILE`` writes under that
    code, and as ``exotune serve --demo`` seeds (seed 0, ``mixed``, eWalk). Returns the
    subject and the seed of its trials' generator.
    """
    match = _COHORT_CODE.fullmatch(code.strip().upper())
    number = int(match.group(1)) if match else 0
    if not 1 <= number <= MAX_COHORT_SUBJECTS:
        raise ValueError(
            f"a simulated subject code is SIM-001 … SIM-{MAX_COHORT_SUBJECTS:03d}, not {code!r}"
        )
    deal = draw_cohort(number, seed=seed, exo_model=exo_model, profile=profile)
    return deal[-1]


def simulated_source(
    *,
    profile: str,
    exo_model: str,
    seed: int,
    n_trials: int | None,
    realtime: bool,
    sample_rate_hz: float = 100.0,
    local_clock: Callable[[], float] = time.time,
    on_trial: Callable[[int, Trial], object] | None = None,
    subject_code: str | None = None,
) -> TrialSource:
    """A simulated subject walking the trial protocol ``n_trials`` times (None: forever).

    Without ``subject_code``: a subject of ``profile`` (typical or outlier) drawn from
    ``seed``, coded ``SIM-<seed>``. With it: that subject of the cohort of ``seed`` and
    ``profile`` (typical, outlier or mixed; :func:`cohort_subject`), walking new trials
    (not the ones that cohort's files hold: the thresholds were tuned on those).

    The GRF calibration is the 95th percentile of a separate calibration trial of the
    same subject (what the server's offline replay uses per trial), as a device would
    calibrate its force sensor on the subject before the session.
    """
    if subject_code is None:
        rng = np.random.default_rng(seed)
        subject = draw_subject(rng, code=f"SIM-{seed:03d}", exo_model=exo_model, profile=profile)
    else:
        subject, trials_seed = cohort_subject(
            subject_code, seed=seed, exo_model=exo_model, profile=profile
        )
        rng = np.random.default_rng([trials_seed, 1])  # a later session of that person
    calibration = simulate_trial(subject, rng, sample_rate_hz=sample_rate_hz, trial_index=0)
    reference = grf_reference_level(calibration.trial.grf, DetectorConfig())
    counter = itertools.count(1) if n_trials is None else iter(range(1, n_trials + 1))
    trials = (
        simulate_trial(subject, rng, sample_rate_hz=sample_rate_hz, trial_index=i).trial
        for i in counter
    )
    return TrialSource(
        trials,
        sample_rate_hz=sample_rate_hz,
        grf_reference=reference,
        realtime=realtime,
        local_clock=local_clock,
        on_trial=on_trial,
    )
