"""Benchmark: how long ``exotune --help`` and a few group helps take to start (issue 21).

Each case runs the ``exotune`` entry point (``exotune.cli:app``) in a fresh interpreter
``--repeats`` times and reports the median and the fastest wall time, after one warm-up run.
Bytecode is cached as an installed package's is (``PYTHONPYCACHEPREFIX`` in a temporary
folder, so the checkout stays clean, even where ``PYTHONDONTWRITEBYTECODE`` is set).
``--source DIR`` runs another checkout's ``backend/`` (e.g. ``git archive main`` unpacked),
so before and after are measured with the same interpreter in one run; a bare
``python -c pass`` and ``import typer, rich`` are the floor.

``.venv/bin/python benchmarks/bench_cli_startup.py [--source DIR]``; results with the
machine go into docs/benchmarks.md ("CLI start-up").
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import cpu_model

CASES = (
    ("--help",),
    ("device", "--help"),
    ("device", "run", "--help"),
    ("tune", "--help"),
    ("map", "--help"),
)
ENTRY = "import sys; from exotune.cli import app; app(sys.argv[1:], prog_name='exotune')"


def wall_s(argv: list[str], env: dict[str, str], repeats: int) -> list[float]:
    """Wall times of ``repeats`` runs of ``argv`` (after one warm-up run)."""
    subprocess.run(argv, env=env, capture_output=True, check=False)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(argv, env=env, capture_output=True, check=False)
        times.append(time.perf_counter() - start)
    return times


def main() -> None:
    """Measure every case and print a Markdown table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--source", type=Path, help="another checkout to measure beside this one")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="exotune-pyc-") as cache:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = cache
        env["COLUMNS"] = "100"
        trees: list[tuple[str, dict[str, str]]] = [("this checkout", env)]
        if args.source is not None:
            other = env | {"PYTHONPATH": str(args.source.resolve() / "backend")}
            trees.insert(0, (f"{args.source}", other))
        print(
            f"{platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}, {args.repeats} runs each, "
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n"
        )
        print("| command | tree | median s | fastest s |\n|---|---|---:|---:|")
        floors = {"python -c pass": "pass", "import typer, rich": "import typer, rich.console"}
        for name, code in floors.items():
            times = wall_s([sys.executable, "-c", code], env, args.repeats)
            print(f"| `{name}` | — | {statistics.median(times):.3f} | {min(times):.3f} |")
        for case in CASES:
            for tree, tree_env in trees:
                times = wall_s([sys.executable, "-c", ENTRY, *case], tree_env, args.repeats)
                median, fastest = statistics.median(times), min(times)
                print(f"| `exotune {' '.join(case)}` | {tree} | {median:.3f} | {fastest:.3f} |")


if __name__ == "__main__":
    main()
