"""TH_tr and ICF_tr of statistics-based tuning come from one training run, and say from what.

The packaged files are that run on the simulator's typical cohort (their ``data`` and
provenance say so); when the simulator, the detectors or the definition of a transition
cycle change, `benchmarks/make_population_stats.py` must be re-run, and this test says when.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from importlib.resources import files
from pathlib import Path

import pytest

from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.tuning import (
    PopulationStats,
    population_of_trials,
    population_stats,
    train_on_trials,
)
from exotune.core.types import EXO_MODELS, TRANSITIONS

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "make_population_stats.py"


def packaged(exo: str) -> dict[str, object]:
    text = (files("exotune.core.tuning") / "data" / f"population_icf_{exo}.json").read_text()
    return dict(json.loads(text))


@pytest.fixture(scope="module")
def small_cohort() -> list[Trial]:
    """Two typical simulated subjects, two trials each."""
    cohort = simulate_cohort(2, seed=5, exo_model="ewalk", profile="typical", n_trials=2)
    return [s.trial for _, simulated in cohort for s in simulated]


def test_packaged_statistics_are_current() -> None:
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize("exo", EXO_MODELS)
def test_packaged_statistics_say_they_are_simulated(exo: str) -> None:
    stats = population_stats(exo)
    assert stats.data == "simulated"
    assert stats.provenance.startswith("SIMULATED, not measured")
    assert "simulate_cohort(20" in stats.provenance
    assert packaged(exo)["simulation"] == {
        "seed": {"ewalk": 20240, "autonomyo": 20241}[exo],
        "profile": "typical",
        "n_subjects": 20,
        "n_trials_per_subject": 5,
    }
    assert (stats.n_subjects, stats.n_trials) == (20, 100)
    assert len(stats.stats) == 6
    assert all(s.n >= 50 for s in stats.stats.values())


def test_one_training_run_gives_th_tr_and_icf_tr(small_cohort: list[Trial]) -> None:
    training = train_on_trials(small_cohort, exo_model="ewalk", compare=False)
    stats = population_of_trials(small_cohort, training, note="Test cohort.")
    # TH_tr: the run's threshold set (trained, or Table I where it could not train).
    assert stats.thresholds == training.thresholds.as_dict()
    assert stats.untrained == training.untrained
    assert stats.method == "lr"
    # ICF_tr: the same run's statistics at the transition cycles (positives).
    assert set(stats.stats) == set(TRANSITIONS)
    for t, s in stats.stats.items():
        mine = training.positive_stats[t]
        assert (s.mean, s.std, s.n) == (mine.mean, mine.std, mine.n)
    assert stats.data == "simulated"
    assert (stats.n_trials, stats.n_subjects) == (4, 2)
    assert stats.provenance.startswith("SIMULATED, not measured: 4 labelled trials of 2 subjects")
    assert stats.provenance.endswith("Test cohort.")
    # The file of such a run has the packaged files' fields (they add the simulation's).
    document = stats.to_dict()
    assert set(document) == set(packaged("ewalk")) - {"simulation"}
    assert PopulationStats.from_dict(json.loads(json.dumps(document))) == stats


def test_what_the_trials_were_is_read_from_their_metadata(small_cohort: list[Trial]) -> None:
    training = train_on_trials(small_cohort, exo_model="ewalk", compare=False)
    measured = [
        replace(t, metadata={k: v for k, v in t.metadata.items() if k != "source"})
        for t in small_cohort
    ]
    stats = population_of_trials(measured, training)
    assert stats.data == "measured"
    assert stats.provenance.startswith("Measured: 4 labelled trials")
    stats = population_of_trials([*measured[:1], *small_cohort[1:]], training)
    assert stats.data == "mixed"
    assert stats.provenance.startswith("MIXED: 3 of 4 trials simulated")


def test_a_transition_without_two_cycles_has_no_statistics(small_cohort: list[Trial]) -> None:
    one_trial = small_cohort[:1]  # one labelled transition of each type
    training = train_on_trials(one_trial, exo_model="ewalk", compare=False)
    stats = population_of_trials(one_trial, training)
    assert stats.stats == {}
    assert json.loads(json.dumps(stats.to_dict()))["stats"] == {}  # no NaN in the file
