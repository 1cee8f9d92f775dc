"""Domain types: modes, transitions, detector settings and threshold sets.

Everything here is a frozen value. The numbers come from the paper
(Table I for the default thresholds, section II-E for the search spaces Ω)
and from ``ARCHITECTURE.md`` section 1-2 of the shared design.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from enum import StrEnum
from typing import Any


class Mode(StrEnum):
    """Steady locomotion state of the four-state FSM (Cheng et al. 2021)."""

    WALK = "walk"
    SIT = "sit"
    STAIR_ASCENT = "stair_ascent"
    STAIR_DESCENT = "stair_descent"

    @property
    def code(self) -> int:
        """Small integer used in mode arrays (``MODE_CODES``); -1 means unlabelled."""
        return MODE_CODES[self]

    @classmethod
    def from_code(cls, code: int) -> Mode:
        """Return the mode for an integer code of a mode array."""
        return MODES[code]


MODES: tuple[Mode, ...] = (Mode.WALK, Mode.SIT, Mode.STAIR_ASCENT, Mode.STAIR_DESCENT)
MODE_CODES: dict[Mode, int] = {m: i for i, m in enumerate(MODES)}
UNLABELLED = -1

#: The accuracy window's defaults (ARCHITECTURE 2.3): a switch up to 1.0 s before the label,
#: or up to one gait cycle after it, counts. core.accuracy.AccuracyConfig's defaults; here,
#: beside the other domain constants, so that the command line shows them without importing
#: the numeric modules.
DEFAULT_EARLY_S = 1.0
DEFAULT_LATE_STRIDES = 1.0

#: Tuning's objective variants (core.tuning.objective): Algorithm 2 exactly, with the guard,
#: with the guard and switch costs; and the one tuning minimizes unless told otherwise. Here
#: for the same reason as the accuracy window's defaults.
OBJECTIVE_VARIANTS = ("paper", "guarded", "strict")
DEFAULT_OBJECTIVE = "strict"


class Transition(StrEnum):
    """The six walk-to-other (and back) transitions, written as in the paper."""

    W_S = "W-S"
    S_W = "S-W"
    W_SA = "W-SA"
    SA_W = "SA-W"
    W_SD = "W-SD"
    SD_W = "SD-W"

    @property
    def source(self) -> Mode:
        """Mode the FSM is in before the transition."""
        return _TRANSITION_MODES[self][0]

    @property
    def target(self) -> Mode:
        """Mode the FSM is in after the transition."""
        return _TRANSITION_MODES[self][1]

    @property
    def lower_bounded(self) -> bool:
        """True when the ICF must *exceed* the threshold (W-S, W-SA, W-SD)."""
        return self.source is Mode.WALK

    @property
    def pair(self) -> Pair:
        """The tuning pair this transition belongs to."""
        return _PAIR_OF[self]

    @classmethod
    def between(cls, source: Mode, target: Mode) -> Transition | None:
        """Return the transition ``source → target``, or None if the FSM has no such edge."""
        return _TRANSITION_BY_MODES.get((source, target))


_TRANSITION_MODES: dict[Transition, tuple[Mode, Mode]] = {
    Transition.W_S: (Mode.WALK, Mode.SIT),
    Transition.S_W: (Mode.SIT, Mode.WALK),
    Transition.W_SA: (Mode.WALK, Mode.STAIR_ASCENT),
    Transition.SA_W: (Mode.STAIR_ASCENT, Mode.WALK),
    Transition.W_SD: (Mode.WALK, Mode.STAIR_DESCENT),
    Transition.SD_W: (Mode.STAIR_DESCENT, Mode.WALK),
}
_TRANSITION_BY_MODES = {modes: t for t, modes in _TRANSITION_MODES.items()}
TRANSITIONS: tuple[Transition, ...] = tuple(Transition)


class Pair(StrEnum):
    """Thresholds are tuned in pairs (paper section II-E)."""

    SIT = "W-S/S-W"
    STAIR_ASCENT = "W-SA/SA-W"
    STAIR_DESCENT = "W-SD/SD-W"

    @property
    def transitions(self) -> tuple[Transition, Transition]:
        """The (walk → other, other → walk) transitions of this pair."""
        return _PAIR_TRANSITIONS[self]

    @property
    def bounds_deg(self) -> tuple[float, float]:
        """Search space Ω of both thresholds of the pair (deg or deg/s)."""
        return SEARCH_SPACE[self]

    @classmethod
    def parse(cls, text: str) -> Pair:
        """Parse ``"W-SD/SD-W"``, ``"SD"``, ``"stair_descent"`` and similar spellings."""
        key = text.strip().upper().replace("_", "-")
        for pair in cls:
            names = {pair.value, *(t.value for t in pair.transitions), pair.name.replace("_", "-")}
            short = pair.transitions[0].value.split("-")[1]
            if key in names or key == short:
                return pair
        raise ValueError(f"unknown transition pair {text!r}; use one of {[p.value for p in cls]}")


_PAIR_TRANSITIONS: dict[Pair, tuple[Transition, Transition]] = {
    Pair.SIT: (Transition.W_S, Transition.S_W),
    Pair.STAIR_ASCENT: (Transition.W_SA, Transition.SA_W),
    Pair.STAIR_DESCENT: (Transition.W_SD, Transition.SD_W),
}
_PAIR_OF = {t: p for p, ts in _PAIR_TRANSITIONS.items() for t in ts}

#: Search spaces Ω (paper section II-E).
SEARCH_SPACE: dict[Pair, tuple[float, float]] = {
    Pair.SIT: (-60.0, 60.0),
    Pair.STAIR_ASCENT: (30.0, 65.0),
    Pair.STAIR_DESCENT: (0.0, 25.0),
}


class ICF(StrEnum):
    """Instantaneous characteristic features (paper Table I)."""

    MHF_ANGLE = "ICF-1"  # θ at maximum hip flexion
    MHF_MINUS_HS = "ICF-2"  # θ at the last MHF minus θ at the following heel strike
    THR_VELOCITY = "ICF-3"  # θ̇ when θ enters the THR band


ICF_OF: dict[Transition, ICF] = {
    Transition.W_S: ICF.THR_VELOCITY,
    Transition.S_W: ICF.THR_VELOCITY,
    Transition.W_SA: ICF.MHF_ANGLE,
    Transition.SA_W: ICF.MHF_ANGLE,
    Transition.W_SD: ICF.MHF_MINUS_HS,
    Transition.SD_W: ICF.MHF_MINUS_HS,
}


#: Safe envelope of ``DetectorConfig.icf2_max_mhf_age_s`` (s). Below 0.5 s the heel strikes
#: of a slow stair descent (MHF ≈ a quarter of a 2 s stride before the heel strike) would
#: lose their ICF-2, and a FSM in stair descent could never leave it (SD-W fires on ICF-2
#: only); a slow ascent's MHFs would go unjudged likewise (the FSM judges an MHF at the heel
#: strike that pairs with it). Above 2 s (a whole slow stair stride, Bovi 2011: 1.5 ±
#: 0.19 s) the MHF can no longer be of the swing that ends in this heel strike, and a short
#: sit pairs its seated thigh peak with the stand-up's loading again (a false switch out of
#: walk: stair ascent, judged first, or stair descent).
ICF2_MAX_MHF_AGE_BOUNDS_S = (0.5, 2.0)


class ThresholdOutOfBoundsError(ValueError):
    """A device-facing value lies outside the safe envelope: a threshold outside Ω, a THR band
    or detector setting outside its documented bounds (:data:`ENVELOPE`), or a non-finite number."""


@dataclass(frozen=True, slots=True)
class DetectorConfig:
    """Settings of the MHF, HS and THR detectors (ARCHITECTURE 2.1).

    All durations are in seconds and all filters are designed from the sample
    rate, so the same movement gives the same events at 100, 200 or 500 Hz.

    Attributes
    ----------
    velocity_cutoff_hz
        Cut-off of the causal 2nd-order Butterworth low-pass applied to the
        backward-difference thigh velocity (only when the trial has no velocity).
    acceleration_cutoff_hz
        Cut-off of the causal low-pass applied to the difference of θ̇ (θ̈ estimate).
    mhf_lead_s
        How far ahead of the peak the MHF detector aims; None means the group delay
        of the velocity filter plus half a sample, which cancels the filter's lag.
    mhf_velocity_band_deg_s, mhf_max_band_deg_s
        MHF fires when θ̇ falls from above its band to at or below it. The band
        is adaptive: ``clip(−θ̈ · lead, mhf_velocity_band_deg_s, mhf_max_band_deg_s)``,
        i.e. the detector fires when the (delayed) θ̇ predicts the peak within
        ``lead``, whatever the curvature of the peak.
    mhf_arm_velocity_deg_s
        θ̇ must have exceeded this since the last MHF (a real swing), so the
        small loading-response bump of the thigh after heel strike is ignored.
    mhf_min_angle_deg
        No MHF below this thigh angle (standing sway).
    mhf_refractory_s
        Minimum time between two MHF events.
    mhf_requires_swing
        Only accept an MHF while the foot is unloaded (GRF below the release
        level): maximum hip flexion is a swing-phase event.
    icf2_max_mhf_age_s
        A heel strike pairs with the last MHF since the previous heel strike only if
        that MHF is at most this old; otherwise its ICF-2 is NaN (it never switches).
        A swing's MHF is detected 0.04–0.27 s before the heel strike that ends it on
        simulated trials (15 524 swings, stairs included, strides up to 1.9 s), and about
        a quarter of a stride before it in slow stair descent (≈ 0.5 s at 2 s strides); a
        seated thigh peak detected as an MHF comes 3.3–7.7 s before the stand-up's
        loading (180 simulated light-seat trials). The default, 1 s, keeps the first
        with a factor of two and drops the second. Bounds: ``ICF2_MAX_MHF_AGE_BOUNDS_S``.
        The same pairing decides which MHFs the FSM judges for W-SA / SA-W, and when: at
        the heel strike that pairs with them (``events.swing_confirmed``).
    hs_threshold_fraction, hs_release_fraction
        HS fires when GRF rises through ``hs_threshold_fraction × reference``
        after having been below ``hs_release_fraction × reference`` (hysteresis).
        Default 0.15 rather than ARCHITECTURE's 0.2: at 0.2 the second heel
        strike of the real force-plate recording (tests/data) is detected 33 ms
        after its onset at 60 Hz; at 0.15 both are within 17 ms.
    hs_reference_percentile
        Offline, the reference GRF is this percentile of the trial's GRF, so the
        unit of GRF does not matter.
    grf_reference
        Fixed reference GRF (in the trial's unit). Online detection (the device)
        must set it; offline it overrides the percentile.
    hs_refractory_s
        Minimum time between two heel strikes.
    thr_hysteresis_deg
        After θ entered the THR band from below, it must fall this far below the
        band before another entry from below counts (and likewise from above).
    """

    velocity_cutoff_hz: float = 12.0
    acceleration_cutoff_hz: float = 6.0
    mhf_lead_s: float | None = None
    mhf_velocity_band_deg_s: float = 0.0
    mhf_max_band_deg_s: float = 40.0
    mhf_arm_velocity_deg_s: float = 30.0
    mhf_min_angle_deg: float = 10.0
    mhf_refractory_s: float = 0.3
    mhf_requires_swing: bool = True
    icf2_max_mhf_age_s: float = 1.0
    hs_threshold_fraction: float = 0.15
    hs_release_fraction: float = 0.075
    hs_reference_percentile: float = 95.0
    grf_reference: float | None = None
    hs_refractory_s: float = 0.3
    thr_hysteresis_deg: float = 2.0

    def __post_init__(self) -> None:
        if not 0 < self.hs_release_fraction < self.hs_threshold_fraction < 1:
            raise ValueError("need 0 < hs_release_fraction < hs_threshold_fraction < 1")
        if self.velocity_cutoff_hz <= 0 or self.acceleration_cutoff_hz <= 0:
            raise ValueError("velocity_cutoff_hz and acceleration_cutoff_hz must be positive")
        if not 0 <= self.mhf_velocity_band_deg_s <= self.mhf_max_band_deg_s:
            raise ValueError("need 0 <= mhf_velocity_band_deg_s <= mhf_max_band_deg_s")
        if self.mhf_lead_s is not None and not 0 <= self.mhf_lead_s < 0.2:
            raise ValueError("mhf_lead_s must lie in [0, 0.2) s")
        if self.grf_reference is not None and not self.grf_reference > 0:
            raise ValueError("grf_reference must be positive")
        if not 0 < self.hs_reference_percentile <= 100:
            raise ValueError("hs_reference_percentile must lie in (0, 100]")
        for name in ("mhf_refractory_s", "hs_refractory_s", "thr_hysteresis_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must not be negative")
        if not self.mhf_arm_velocity_deg_s > 0:
            raise ValueError("mhf_arm_velocity_deg_s must be positive")
        low, high = ICF2_MAX_MHF_AGE_BOUNDS_S
        if not low <= self.icf2_max_mhf_age_s <= high:
            raise ValueError(f"icf2_max_mhf_age_s must lie in [{low:g}, {high:g}] s")

    def lead_s(self, sample_rate_hz: float) -> float:
        """Lead of the MHF detector: the velocity filter's delay plus half a sample."""
        if self.mhf_lead_s is not None:
            return self.mhf_lead_s
        from .signals import butterworth_delay_s

        return butterworth_delay_s(sample_rate_hz, self.velocity_cutoff_hz) + 0.5 / sample_rate_hz

    def to_dict(self) -> dict[str, Any]:
        """Return the settings as a JSON-ready dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DetectorConfig:
        """Build settings from a dict, refusing unknown keys."""
        if not isinstance(data, Mapping):
            raise ValueError("'detector' must be an object of detector settings")
        known = {f.name: f for f in fields(cls)}
        unknown = set(data) - set(known)
        if unknown:
            raise ValueError(f"unknown detector settings: {sorted(unknown)}")
        for name, value in data.items():
            if name == "mhf_requires_swing":
                if not isinstance(value, bool):
                    raise ValueError(f"detector setting {name} must be true or false")
            elif value is None and name in _OPTIONAL_DETECTOR_SETTINGS:
                continue
            elif isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"detector setting {name} must be a number, got {value!r}")
            elif not math.isfinite(value):
                raise ValueError(f"detector setting {name} must be a finite number")
        return cls(**dict(data))


_OPTIONAL_DETECTOR_SETTINGS = frozenset({"grf_reference", "mhf_lead_s"})


@dataclass(frozen=True, slots=True)
class Bound:
    """The safe range of one device-facing setting and why (ARCHITECTURE 2.10)."""

    low: float
    high: float
    reason: str


#: The safe envelope of every device-facing setting besides the six thresholds (whose envelope
#: is Ω). A document outside it is refused at propose, approve and import, and by the device
#: client before it applies it: each bound keeps the detectors doing what they are for.
ENVELOPE: dict[str, Bound] = {
    "thr_band_low_deg": Bound(
        30.0,
        90.0,
        "below 30° every walking swing (MHF ≈ 25–30°) enters the band; above 90° a "
        "seated thigh (85–95°) never does, so sitting down could not be detected",
    ),
    "thr_band_width_deg": Bound(
        3.0,
        40.0,
        "narrower than 3° the hysteresis and sensor noise decide the entry; wider "
        "than 40° the band reaches from walking swings to the seat",
    ),
    "velocity_cutoff_hz": Bound(
        2.0,
        50.0,
        "gait is below ~10 Hz: below 2 Hz the filter smears the peak of a swing, "
        "above 50 Hz it passes sensor noise as velocity",
    ),
    "acceleration_cutoff_hz": Bound(1.0, 30.0, "as the velocity filter, one derivative further"),
    "mhf_velocity_band_deg_s": Bound(
        0.0,
        40.0,
        "the MHF fires as θ̇ falls through this band near zero; above 40 deg/s it "
        "fires a fifth of a swing early",
    ),
    "mhf_max_band_deg_s": Bound(
        0.0, 200.0, "the band's adaptive ceiling: a swing peaks at ~200 deg/s"
    ),
    "mhf_arm_velocity_deg_s": Bound(
        5.0,
        200.0,
        "a swing's thigh flexes at 70–250 deg/s (slow to fast walking): below 5 "
        "deg/s sway arms the MHF, above 200 deg/s slow walkers' swings never do",
    ),
    "mhf_min_angle_deg": Bound(
        -10.0, 40.0, "no MHF below it: above 40° the MHF of walking (25–30°) and descent is lost"
    ),
    "mhf_refractory_s": Bound(
        0.05, 1.0, "one MHF per swing: above 1 s a fast stride's (0.8 s) swings are skipped"
    ),
    "icf2_max_mhf_age_s": Bound(
        ICF2_MAX_MHF_AGE_BOUNDS_S[0],
        ICF2_MAX_MHF_AGE_BOUNDS_S[1],
        "the MHF of the swing that ends in this heel strike (see ICF2_MAX_MHF_AGE_BOUNDS_S)",
    ),
    "hs_threshold_fraction": Bound(
        0.05,
        0.6,
        "a heel strike loads the foot: below 5 % of the reference a standing foot's "
        "noise is a heel strike, above 60 % a light step is none",
    ),
    "hs_release_fraction": Bound(0.01, 0.5, "the unloaded level, below the loaded one"),
    "hs_reference_percentile": Bound(50.0, 100.0, "the loaded level of a trial's GRF"),
    "grf_reference": Bound(
        1e-3,
        1e6,
        "any unit (N, kgf, % body weight, raw counts), but a positive, finite level: "
        "near zero every sensor flicker is a heel strike",
    ),
    "hs_refractory_s": Bound(
        0.05, 1.0, "one heel strike per stride: above 1 s a fast stride's are skipped"
    ),
    "thr_hysteresis_deg": Bound(
        0.0, 10.0, "re-entry margin of the THR band; wider than the band's use"
    ),
    "mhf_lead_s": Bound(0.0, 0.2, "the velocity filter's delay; more would fire before the peak"),
}


def envelope_problems(band: tuple[float, float], detector: DetectorConfig) -> list[str]:
    """Describe every THR-band or detector value outside :data:`ENVELOPE` (empty if none)."""
    low, high = band
    values: dict[str, float | None] = {
        "thr_band_low_deg": low,
        "thr_band_width_deg": high - low,
        **{name: getattr(detector, name) for name in ENVELOPE if not name.startswith("thr_band_")},
    }
    problems = []
    for name, value in values.items():
        if value is None:
            continue  # an optional setting left to its default behaviour
        bound = ENVELOPE[name]
        if not (math.isfinite(value) and bound.low <= value <= bound.high):
            problems.append(
                f"{name} = {value:g} is outside the safe envelope [{bound.low:g}, {bound.high:g}] "
                f"({bound.reason})"
            )
    return problems


#: THR band per exoskeleton (paper section II-A).
THR_BAND_DEG: dict[str, tuple[float, float]] = {
    "ewalk": (62.0, 75.0),
    "autonomyo": (55.0, 70.0),
}

#: Default (population) thresholds, paper Table I.
_TABLE_I: dict[str, dict[Transition, float]] = {
    "ewalk": {
        Transition.W_S: 23.32,
        Transition.S_W: -4.32,
        Transition.W_SA: 50.52,
        Transition.SA_W: 51.21,
        Transition.W_SD: 10.37,
        Transition.SD_W: 9.62,
    },
    "autonomyo": {
        Transition.W_S: 23.32,
        Transition.S_W: -4.32,
        Transition.W_SA: 50.52,
        Transition.SA_W: 51.21,
        Transition.W_SD: 13.37,
        Transition.SD_W: 9.62,
    },
}
EXO_MODELS: tuple[str, ...] = tuple(_TABLE_I)


def _check_exo(exo_model: str) -> str:
    key = exo_model.strip().lower()
    if key not in _TABLE_I:
        raise ValueError(f"unknown exoskeleton model {exo_model!r}; use one of {list(EXO_MODELS)}")
    return key


@dataclass(frozen=True, slots=True)
class ThresholdSet:
    """The six transition thresholds plus what a device needs to use them.

    Units: ICF-1 and ICF-2 thresholds in degrees, ICF-3 thresholds in deg/s.
    """

    exo_model: str
    values: tuple[float, float, float, float, float, float]
    thr_band_deg: tuple[float, float]
    detector: DetectorConfig = field(default_factory=DetectorConfig)

    def __post_init__(self) -> None:
        if len(self.values) != len(TRANSITIONS):
            raise ValueError(f"a threshold set has {len(TRANSITIONS)} values")
        low, high = self.thr_band_deg
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"THR band must be two finite angles low < high, got {low}, {high}")

    def __getitem__(self, transition: Transition) -> float:
        return self.values[TRANSITIONS.index(transition)]

    def as_dict(self) -> dict[Transition, float]:
        """Return ``{transition: threshold}``."""
        return dict(zip(TRANSITIONS, self.values, strict=True))

    def with_values(self, updates: Mapping[Transition, float]) -> ThresholdSet:
        """Return a copy with some thresholds replaced."""
        merged = self.as_dict() | {Transition(k): float(v) for k, v in updates.items()}
        values = tuple(merged[t] for t in TRANSITIONS)
        return replace(self, values=values)  # type: ignore[arg-type]

    def out_of_bounds(self) -> list[str]:
        """Describe every threshold outside Ω (empty when all are in bounds)."""
        problems = []
        for transition, value in self.as_dict().items():
            low, high = transition.pair.bounds_deg
            if not math.isfinite(value) or not low <= value <= high:
                problems.append(f"{transition.value} = {value} is outside [{low:g}, {high:g}]")
        return problems

    def envelope_problems(self) -> list[str]:
        """Every device-facing value outside the safe envelope: Ω, the THR band, the detector."""
        return self.out_of_bounds() + envelope_problems(self.thr_band_deg, self.detector)

    def validate(self) -> ThresholdSet:
        """Raise ThresholdOutOfBoundsError unless the set lies in the safe envelope; return self.

        The six thresholds in Ω, the THR band and every detector setting in :data:`ENVELOPE`:
        what may reach a device (ARCHITECTURE 2.10).
        """
        problems = self.envelope_problems()
        if problems:
            raise ThresholdOutOfBoundsError("; ".join(problems))
        return self

    @classmethod
    def default(cls, exo_model: str) -> ThresholdSet:
        """Return the paper's Table I population thresholds for ``ewalk`` or ``autonomyo``."""
        key = _check_exo(exo_model)
        table = _TABLE_I[key]
        values = tuple(table[t] for t in TRANSITIONS)
        return cls(exo_model=key, values=values, thr_band_deg=THR_BAND_DEG[key])  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON document shape (see docs/cli.md)."""
        return {
            "exo_model": self.exo_model,
            "thresholds": {t.value: v for t, v in self.as_dict().items()},
            "thr_band_deg": list(self.thr_band_deg),
            "detector": self.detector.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ThresholdSet:
        """Parse the JSON document; a missing band or detector falls back to the defaults."""
        try:
            exo_model = str(data["exo_model"])
            raw = data["thresholds"]
        except KeyError as exc:
            raise ValueError(f"threshold document lacks {exc.args[0]!r}") from None
        if not isinstance(raw, Mapping):
            raise ValueError("'thresholds' must be an object of transition → number")
        names = {t.value for t in TRANSITIONS}
        unknown = set(raw) - names
        missing = names - set(raw)
        if unknown or missing:
            raise ValueError(
                f"'thresholds' must name exactly {sorted(names)}"
                + (f"; unknown {sorted(unknown)}" if unknown else "")
                + (f"; missing {sorted(missing)}" if missing else "")
            )
        values = []
        for t in TRANSITIONS:
            v = raw[t.value]
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"threshold {t.value} must be a number, got {v!r}")
            values.append(float(v))
        key = exo_model.strip().lower()
        band = data.get("thr_band_deg")
        if band is None:
            if key not in THR_BAND_DEG:
                raise ValueError(f"'thr_band_deg' is required for exoskeleton model {exo_model!r}")
            band_t = THR_BAND_DEG[key]
        else:
            if (
                not isinstance(band, list | tuple)
                or len(band) != 2
                or any(isinstance(b, bool) or not isinstance(b, int | float) for b in band)
            ):
                raise ValueError("'thr_band_deg' must be [low, high], two numbers in degrees")
            band_t = (float(band[0]), float(band[1]))
        detector = DetectorConfig.from_dict(data.get("detector") or {})
        return cls(exo_model=key, values=tuple(values), thr_band_deg=band_t, detector=detector)  # type: ignore[arg-type]

    def to_json(self) -> str:
        """Serialize to JSON text."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=False)

    @classmethod
    def from_json(cls, text: str) -> ThresholdSet:
        """Parse JSON text produced by ``to_json`` (or written by hand)."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"threshold file is not valid JSON: {exc}") from None
        if not isinstance(data, Mapping):
            raise ValueError("threshold file must hold a JSON object")
        return cls.from_dict(data)
