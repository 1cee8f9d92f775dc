"""Write the packaged population statistics of SBA (eq. 5): TH_tr and ICF_tr of one run.

No real population data ship with exotune, so the statistics come from the
simulator's *typical* cohort: ``N_SUBJECTS`` subjects × 5 protocol trials per
exoskeleton, trained exactly as ``exotune train --population-out`` trains labelled
trial files (``exotune.core.tuning.train_on_trials`` and ``population_of_trials``):
events with the Table I band and detector settings, LR thresholds (TH_tr; Table I
where a transition cannot be trained, listed under ``untrained``) and the ICF
statistics at the same trials' transition cycles (ICF_tr). The files say they are
simulated (``data``, ``provenance``). Re-run after any change to the simulator, the
detectors or the definition of a transition cycle:

    .venv/bin/python benchmarks/make_population_stats.py
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from exotune.core.sim import simulate_cohort
from exotune.core.tuning import population_of_trials, train_on_trials
from exotune.core.types import EXO_MODELS

N_SUBJECTS = 20
N_TRIALS = 5
SEED = {"ewalk": 20240, "autonomyo": 20241}
METHOD = "lr"
OUT = Path(__file__).resolve().parents[1] / "backend/exotune/core/tuning/data"


def statistics_text(exo: str) -> str:
    """The JSON text of one exoskeleton's packaged statistics."""
    cohort = simulate_cohort(
        N_SUBJECTS, seed=SEED[exo], exo_model=exo, profile="typical", n_trials=N_TRIALS
    )
    trials = [s.trial for _, simulated in cohort for s in simulated]
    training = train_on_trials(trials, exo_model=exo, method=METHOD, compare=False)
    note = (
        f"Cohort: exotune.core.sim.simulate_cohort({N_SUBJECTS}, seed={SEED[exo]}, "
        f"exo_model={exo!r}, profile='typical', n_trials={N_TRIALS}); written by "
        "benchmarks/make_population_stats.py."
    )
    stats = population_of_trials(trials, training, note=note)
    simulation = {
        "seed": SEED[exo],
        "profile": "typical",
        "n_subjects": N_SUBJECTS,
        "n_trials_per_subject": N_TRIALS,
    }
    return json.dumps(stats.to_dict() | {"simulation": simulation}, indent=2) + "\n"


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
        text = statistics_text(exo)
        path = OUT / f"population_icf_{exo}.json"
        if args.check:
            if path.read_text(encoding="utf-8") != text:
                stale.append(path.name)
            continue
        path.write_text(text, encoding="utf-8")
        data = json.loads(text)
        print(f"wrote {path}")
        for key, s in data["stats"].items():
            th = data["thresholds"][key]
            origin = "Table I" if key in data["untrained"] else METHOD
            print(
                f"  {key:5s} TH_tr {th:7.2f} ({origin:7s})  ICF_tr mean {s['mean']:8.3f} "
                f"std {s['std']:7.3f} n {s['n']}"
            )

    if stale:
        print(f"stale: {', '.join(stale)}; re-run benchmarks/make_population_stats.py")
        sys.exit(1)


if __name__ == "__main__":
    main()
