"""The dashboard ships inside the package: every frontend file is declared package data."""

from __future__ import annotations

import tomllib
from fnmatch import fnmatch
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGE = REPO / "backend" / "exotune"


def test_every_frontend_file_is_package_data() -> None:
    globs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"
    ]["exotune"]
    files = [
        p.relative_to(PACKAGE).as_posix() for p in (PACKAGE / "frontend").rglob("*") if p.is_file()
    ]
    assert files
    # fnmatch's * also crosses "/", so match folder by folder as setuptools does.
    missing = [
        f for f in files if not any(fnmatch(f, g) and f.count("/") == g.count("/") for g in globs)
    ]
    assert not missing, f"add these to [tool.setuptools.package-data] in pyproject.toml: {missing}"
