"""The training population of statistics-based tuning: ``TH_tr`` and ``ICF_tr`` of eq. 5.

Eq. 5 scales the threshold trained on a population by the ratio of a subject's ICF
statistics to that population's, so both must describe one population: a file of
:class:`PopulationStats` carries the thresholds trained on some labelled trials and the
ICF statistics at the same trials' transition cycles, both from one run of
:func:`train_on_trials` (``exotune train --population-out``). The packaged files
(``data/population_icf_<exo>.json``) are such a run on the simulator's typical cohort
and say so (``data``: ``"simulated"``, ``provenance``); replace them with a run on
real training data when it exists.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib.resources import files
from typing import Any, Literal, Protocol

import numpy as np

from ..pipeline import ProcessedTrial, icf_observations, process_trial
from ..training import IcfSamples, PopulationTraining, train_population
from ..trial import Trial
from ..types import TRANSITIONS, ThresholdSet, Transition
from .result import PairNotTunable, TuningError

#: What the trials of a population were: all simulated, all measured, or both.
DATA_KINDS = ("simulated", "measured", "mixed")


class MeanStd(Protocol):
    """Anything with ``mean``, ``std`` and ``n`` (e.g. ``training.IcfStats``)."""

    @property
    def mean(self) -> float: ...

    @property
    def std(self) -> float: ...

    @property
    def n(self) -> int: ...


@dataclass(frozen=True, slots=True)
class IcfSummary:
    """Mean, sample standard deviation (ddof=1) and count of ICF values."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float] | np.ndarray) -> IcfSummary:
        """Summarize ICF values (std nan with fewer than two)."""
        arr = np.asarray(values, dtype=np.float64)
        n = int(arr.size)
        mean = float(np.mean(arr)) if n else math.nan
        std = float(np.std(arr, ddof=1)) if n >= 2 else math.nan
        return cls(mean, std, n)


@dataclass(frozen=True)
class PopulationStats:
    """``TH_tr`` and ``ICF_tr`` of eq. 5: one population's thresholds and ICF statistics.

    Attributes
    ----------
    exo_model
        The exoskeleton the population wore.
    stats
        ICF statistics at the population's transition cycles, per transition.
    provenance
        Where the numbers come from, in words (simulated files start with "SIMULATED").
    thresholds
        ``TH_tr``: the thresholds of the training run that produced ``stats``.
    untrained
        Transitions whose ``TH_tr`` is the Table I default because the population's
        samples could not train it, with the reason (e.g. no steady-state negatives).
    data
        ``"simulated"``, ``"measured"`` or ``"mixed"`` (empty: not stated).
    method, n_trials, n_subjects
        The training run: classifier, and how many trials of how many subjects.
    """

    exo_model: str
    stats: Mapping[Transition, IcfSummary]
    provenance: str = ""
    thresholds: Mapping[Transition, float] | None = None
    untrained: Mapping[Transition, str] = field(default_factory=dict)
    data: str = ""
    method: str = ""
    n_trials: int = 0
    n_subjects: int = 0

    def training_threshold(self, transition: Transition) -> float:
        """``TH_tr`` of eq. 5: the threshold trained on this population.

        Raises
        ------
        PairNotTunable
            When the statistics carry no threshold for ``transition``: a threshold of
            another population (e.g. Table I) would mix two populations in eq. 5.
        """
        if self.thresholds is None or transition not in self.thresholds:
            raise PairNotTunable(
                f"{transition.value}: the population ICF statistics carry no threshold "
                "TH_tr trained on the same population; eq. 5 needs both from one training run"
            )
        return float(self.thresholds[transition])

    @classmethod
    def from_training(
        cls,
        training: PopulationTraining,
        *,
        provenance: str,
        data: str = "",
        n_trials: int = 0,
        n_subjects: int = 0,
    ) -> PopulationStats:
        """Take ``TH_tr`` and ``ICF_tr`` from one population training run.

        ``TH_tr`` is the run's threshold set: trained where the samples allowed, the
        Table I default (listed in ``untrained``) elsewhere. ``ICF_tr`` are the
        positives' statistics; transitions with fewer than two positives have none.
        """
        stats = {
            t: IcfSummary(float(s.mean), float(s.std), int(s.n))
            for t, s in training.positive_stats.items()
            if s.n >= 2 and math.isfinite(s.mean) and math.isfinite(s.std)
        }
        return cls(
            exo_model=training.thresholds.exo_model,
            stats=stats,
            provenance=provenance,
            thresholds=training.thresholds.as_dict(),
            untrained=dict(training.untrained),
            data=data,
            method=training.method,
            n_trials=n_trials,
            n_subjects=n_subjects,
        )

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON shape of the statistics files (``exotune train --population-out``)."""
        return {
            "exo_model": self.exo_model,
            "data": self.data,
            "provenance": self.provenance,
            "method": self.method,
            "n_trials": self.n_trials,
            "n_subjects": self.n_subjects,
            "thresholds": (
                None
                if self.thresholds is None
                else {t.value: float(v) for t, v in self.thresholds.items()}
            ),
            "untrained": {t.value: reason for t, reason in self.untrained.items()},
            "stats": {
                t.value: {"mean": s.mean, "std": s.std, "n": s.n} for t, s in self.stats.items()
            },
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PopulationStats:
        """Parse the JSON shape of ``to_dict`` (extra keys such as ``simulation`` are ignored)."""
        try:
            stats = {
                Transition(k): IcfSummary(float(v["mean"]), float(v["std"]), int(v["n"]))
                for k, v in data["stats"].items()
            }
            raw_th = data.get("thresholds")
            thresholds = (
                None if raw_th is None else {Transition(k): float(v) for k, v in raw_th.items()}
            )
            untrained = {Transition(k): str(v) for k, v in (data.get("untrained") or {}).items()}
            return cls(
                exo_model=str(data["exo_model"]),
                stats=stats,
                provenance=str(data.get("provenance", "")),
                thresholds=thresholds,
                untrained=untrained,
                data=str(data.get("data", "")),
                method=str(data.get("method", "")),
                n_trials=int(data.get("n_trials", 0)),
                n_subjects=int(data.get("n_subjects", 0)),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"malformed population ICF statistics: {exc}") from None


def population_stats(exo_model: str) -> PopulationStats:
    """Load the packaged population statistics of ``ewalk`` or ``autonomyo``.

    Each file states where its numbers come from in ``data`` and ``provenance``.
    """
    key = exo_model.strip().lower()
    resource = files("exotune.core.tuning") / "data" / f"population_icf_{key}.json"
    if not resource.is_file():
        raise TuningError(f"no population ICF statistics are shipped for exoskeleton {exo_model!r}")
    return PopulationStats.from_dict(json.loads(resource.read_text(encoding="utf-8")))


def icf_samples(processed: Sequence[ProcessedTrial]) -> dict[Transition, IcfSamples]:
    """The ICF samples of every transition: transition cycles and steady-state events."""
    samples = {}
    for transition in TRANSITIONS:
        obs = icf_observations(processed, transition)
        samples[transition] = IcfSamples(positives=obs.positives, negatives=obs.negatives)
    return samples


def train_on_trials(
    trials: Sequence[Trial | ProcessedTrial],
    *,
    exo_model: str,
    method: Literal["lr", "svm"] = "lr",
    seed: int = 0,
    compare: bool = True,
) -> PopulationTraining:
    """Population training on labelled trials (ARCHITECTURE 2.7), events with Table I settings.

    Raw trials are processed with the THR band and detector settings of
    ``ThresholdSet.default(exo_model)``; the ICF samples come from
    :func:`~exotune.core.pipeline.icf_observations`, the same definition of a
    transition cycle that statistics-based tuning applies to a subject.
    """
    defaults = ThresholdSet.default(exo_model)
    processed = [t if isinstance(t, ProcessedTrial) else process_trial(t, defaults) for t in trials]
    return train_population(
        icf_samples(processed), exo_model=exo_model, method=method, seed=seed, compare=compare
    )


def population_of_trials(
    trials: Sequence[Trial | ProcessedTrial],
    training: PopulationTraining,
    *,
    note: str = "",
) -> PopulationStats:
    """The SBA statistics of a training run on ``trials``, labelled with where they come from.

    ``data`` is ``"simulated"`` when every trial's metadata says ``source: simulated``
    (what ``exotune simulate`` writes), ``"mixed"`` when some do, else ``"measured"``;
    the provenance starts with "SIMULATED, not measured" for simulated data. ``note``
    is appended to the provenance (e.g. the simulator's seed).
    """
    raw = [t.trial if isinstance(t, ProcessedTrial) else t for t in trials]
    simulated = sum(t.metadata.get("source") == "simulated" for t in raw)
    kind = "simulated" if simulated == len(raw) else "mixed" if simulated else "measured"
    subjects = {t.subject for t in raw if t.subject}
    exo = training.thresholds.exo_model
    head = {
        "simulated": "SIMULATED, not measured",
        "mixed": f"MIXED: {simulated} of {len(raw)} trials simulated",
        "measured": "Measured",
    }[kind]
    provenance = (
        f"{head}: {len(raw)} labelled trials of {len(subjects)} subjects ({exo}); events "
        f"detected with the Table I band and detector settings; TH_tr = thresholds trained "
        f"by {training.method.upper()} (population training, Table I where a transition "
        "could not be trained: see untrained); ICF_tr = mean and sample std (ddof=1) of the "
        "ICF at the same trials' ground-truth transition cycles."
    )
    if note:
        provenance += " " + note
    return PopulationStats.from_training(
        training, provenance=provenance, data=kind, n_trials=len(raw), n_subjects=len(subjects)
    )
