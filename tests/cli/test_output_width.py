"""The CLI's tables are printed whole when stdout is no terminal (a pipe, a file).

rich's console falls back to 80 columns there, which cut the import table's last columns
(issue 18). A real process with stdout to a pipe and no ``COLUMNS`` (the CliRunner and the
xdist workers differ from a shell in both; tests/conftest.py).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from api.test_live_server import EXOTUNE
from exotune.core.sim import draw_subject, simulate_trial
from exotune.core.trialio import write_trial

#: A file name as long as the ones recording software writes.
LONG_NAME = "2026-12-24_session-03_knee-prosthesis_level-walking_trial-0007_raw-export.csv"


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import numpy as np

    root = tmp_path_factory.mktemp("width")
    subject = draw_subject(
        np.random.default_rng(1), code="P01", exo_model="ewalk", profile="typical"
    )
    trial = simulate_trial(subject, np.random.default_rng(2), sample_rate_hz=100.0).trial
    (root / "trials").mkdir()
    write_trial(trial, root / "trials" / LONG_NAME)
    return root


def _import_table(folder: Path, **env: str) -> list[str]:
    """The lines of ``import-trials --dry-run`` as a pipe receives them."""
    environ = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    environ |= {"EXOTUNE_DATA_DIR": str(folder / "data")} | env
    done = subprocess.run(
        [EXOTUNE, "import-trials", str(folder / "trials"), "--subject", "P01", "--dry-run"],
        capture_output=True,
        text=True,
        env=environ,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


def test_a_pipe_gets_the_whole_table(folder: Path) -> None:
    lines = _import_table(folder)
    header = next(line for line in lines if line.startswith("┃ file"))
    for column in ("samples", "rate (Hz)", "jitter", "resampled", "labels", "problems"):
        assert column in header
    assert header.rstrip().endswith("warnings ┃")
    (row,) = [line for line in lines if LONG_NAME in line]
    assert row.rstrip().endswith("0 │")  # the warnings column, not cut
    assert "…" not in "\n".join(lines)
    assert max(len(line) for line in lines) > 80


def test_columns_sets_the_width_and_a_long_file_name_folds(folder: Path) -> None:
    """A terminal's width (COLUMNS) is kept: the file name folds, every figure is shown."""
    table = [line for line in _import_table(folder, COLUMNS="100") if line[:1] in "┏┃┡│└"]
    assert max(len(line) for line in table) <= 100
    header = next(line for line in table if line.startswith("┃ file"))
    for column in ("samples", "rate (Hz)", "jitter", "resampled", "labels", "problems"):
        assert column in header
    assert header.rstrip().endswith("warnings ┃")
    rows = [line for line in table if line.startswith("│")]
    figures = [cell.strip() for cell in rows[0].split("│")[2:-1]]
    assert len(figures) == 7
    assert all(figures)
    assert figures[1:4] == ["100", "0.0%", "no"]
    assert "".join(line.split("│")[1].strip() for line in rows) == LONG_NAME
