"""The packaged population ICF statistics are what their generator script computes today.

They are simulated (their provenance says so); when the simulator or the detectors change,
`benchmarks/make_population_stats.py` must be re-run, and this test says when.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from exotune.core.tuning import population_stats

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "make_population_stats.py"


def test_packaged_statistics_are_current() -> None:
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_packaged_statistics_say_they_are_simulated() -> None:
    for exo in ("ewalk", "autonomyo"):
        stats = population_stats(exo)
        assert stats.provenance.startswith("SIMULATED, not measured")
        assert len(stats.stats) == 6
        assert all(s.n >= 50 for s in stats.stats.values())
