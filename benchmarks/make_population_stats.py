"""Write the packaged population ICF statistics that SBA divides by (eq. 5, ICF_tr).

No real population data ship with exotune, so the statistics come from the
simulator's *typical* cohort: ``N_SUBJECTS`` subjects × 5 protocol trials per
exoskeleton, events detected with the Table I thresholds' band and detector
settings, ICF samples at the ground-truth transition cycles collected with
``pipeline.icf_observations`` and summarized by ``training.train_population``
(mean and sample std, ddof=1, of the positives). Re-run after any change to the
simulator or the detectors:

    .venv/bin/python benchmarks/make_population_stats.py
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from exotune.core.pipeline import icf_observations, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.training import IcfSamples, train_population
from exotune.core.tuning import PopulationStats
from exotune.core.types import EXO_MODELS, TRANSITIONS, ThresholdSet

N_SUBJECTS = 20
SEED = {"ewalk": 20240, "autonomyo": 20241}
OUT = Path(__file__).resolve().parents[1] / "backend/exotune/core/tuning/data"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--check",
        action="store_true",
        help="write nothing; exit 1 if the packaged files differ from a fresh computation",
    )
    args = parser.parse_args()
    stale = []
    for exo in EXO_MODELS:
        base = ThresholdSet.default(exo)
        cohort = simulate_cohort(N_SUBJECTS, seed=SEED[exo], exo_model=exo, profile="typical")
        processed = [process_trial(s.trial, base) for _, trials in cohort for s in trials]
        samples = {}
        for t in TRANSITIONS:
            obs = icf_observations(processed, t)
            samples[t] = IcfSamples(obs.positives, obs.negatives)
        training = train_population(samples, exo_model=exo, compare=False)
        provenance = (
            f"SIMULATED, not measured: exotune.core.sim.simulate_cohort({N_SUBJECTS}, "
            f"seed={SEED[exo]}, exo_model={exo!r}, profile='typical'), 5 trials per subject, "
            "events detected with the Table I band and default detector settings; ICF at the "
            "ground-truth transition cycles (pipeline.icf_observations positives), mean and "
            "std (ddof=1) from training.train_population. Written by "
            "benchmarks/make_population_stats.py."
        )
        stats = PopulationStats.from_training(exo, training.positive_stats, provenance)
        data = stats.to_dict() | {"seed": SEED[exo], "n_subjects": N_SUBJECTS}
        path = OUT / f"population_icf_{exo}.json"
        text = json.dumps(data, indent=2) + "\n"
        if args.check:
            if path.read_text(encoding="utf-8") != text:
                stale.append(path.name)
            continue
        path.write_text(text, encoding="utf-8")
        print(f"wrote {path}")
        for t, s in stats.stats.items():
            print(f"  {t.value:5s} mean {s.mean:8.3f} std {s.std:7.3f} n {s.n}")

    if stale:
        print(f"stale: {', '.join(stale)}; re-run benchmarks/make_population_stats.py")
        sys.exit(1)


if __name__ == "__main__":
    main()
