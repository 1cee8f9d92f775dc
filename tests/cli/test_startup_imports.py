"""``exotune --help`` and the group helps import no heavy module (issue 21).

Each help runs in a fresh interpreter, as the ``exotune`` script does, and reports which
modules it imported; none of the numeric stack (numpy, scipy, scikit-learn, scikit-optimize),
the server stack (SQLAlchemy, FastAPI, the server package, uvicorn) or the plotting and file
libraries may be among them. What it costs in seconds is a benchmark (docs/benchmarks.md,
"CLI start-up"), never a test.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

#: Top-level packages (and exotune's own heavy subpackages) a help must not import.
HEAVY = (
    "numpy",
    "scipy",
    "sklearn",
    "skopt",
    "sqlalchemy",
    "alembic",
    "fastapi",
    "starlette",
    "uvicorn",
    "plotly",
    "matplotlib",
    "pyarrow",
    "httpx",
    "paho",
    "cryptography",
    "exotune.server",
    "exotune.device",
    "exotune.core.events",
    "exotune.core.pipeline",
    "exotune.core.tuning",
    "exotune.core.training",
)

#: Run the app as the ``exotune`` script does ([project.scripts] exotune.cli:app), then print
#: the heavy modules now imported as one JSON list on stderr.
PROBE = f"""
import json, sys
from exotune.cli import app
try:
    app(sys.argv[1:], prog_name="exotune")
except SystemExit:
    pass
heavy = {HEAVY!r}
found = sorted(m for m in sys.modules if any(m == h or m.startswith(h + ".") for h in heavy))
sys.stderr.write("\\nIMPORTED " + json.dumps(found) + "\\n")
"""


def imported_by(*args: str) -> tuple[str, list[str]]:
    """The help text of ``exotune ARGS`` and the heavy modules it imported."""
    done = subprocess.run(
        [sys.executable, "-c", PROBE, *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    line = done.stderr.rstrip().rpartition("\nIMPORTED ")[2]
    return done.stdout, json.loads(line)


@pytest.mark.parametrize(
    "args",
    [
        ("--help",),
        ("device", "--help"),
        ("device", "run", "--help"),
        ("device", "conformance", "--help"),
        ("subjects", "--help"),
        ("map", "--help"),
        ("tune", "--help"),
        ("evaluate", "--help"),
        ("serve", "--help"),
    ],
    ids=" ".join,
)
def test_help_imports_no_heavy_module(args: tuple[str, ...]) -> None:
    shown, heavy = imported_by(*args)
    assert "Usage" in shown  # the help was printed, not an error
    assert heavy == [], f"`exotune {' '.join(args)}` imported {heavy}"


def test_the_probe_sees_a_command_that_does_import_them() -> None:
    """The probe is not blind: a command that runs the numeric core shows it imported (here
    up to its error about the missing file)."""
    _, heavy = imported_by("evaluate", "no-such-trial.csv")
    assert "numpy" in heavy
    assert "exotune.core.pipeline" in heavy
