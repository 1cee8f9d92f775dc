"""The wheel carries the dashboard and the migrations, which live at the top level of the repo.

``frontend/`` and ``migrations/`` are mapped into the package as ``exotune.frontend`` and
``exotune.migrations`` (pyproject.toml ``package-dir``, setup.py). A wheel is built from a copy
of the sources, installed into a folder of its own, and asked for its files from there.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SOURCES = ["pyproject.toml", "setup.py", "README.md", "backend", "frontend", "migrations"]


def _tracked_files(folder: str) -> list[str]:
    """The files of a top-level folder as the package names them (``exotune/<folder>/…``)."""
    root = REPO / folder
    return sorted(
        f"exotune/{folder}/{p.relative_to(root).as_posix()}"
        for p in root.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    )


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A wheel built from a clean copy of the sources (no build/ or egg-info in the repo)."""
    source = tmp_path_factory.mktemp("source")
    for name in SOURCES:
        if (REPO / name).is_dir():
            skip = shutil.ignore_patterns("__pycache__", "*.egg-info")
            shutil.copytree(REPO / name, source / name, ignore=skip)
        else:
            shutil.copy2(REPO / name, source / name)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         "--wheel-dir", str(out), str(source)],
        check=True, capture_output=True,
    )  # fmt: skip
    (built,) = out.glob("exotune-*.whl")
    return built


@pytest.mark.parametrize("folder", ["frontend", "migrations"])
def test_the_wheel_holds_every_file_of_the_top_level_folder(wheel: Path, folder: str) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = _tracked_files(folder)
    assert expected
    missing = [name for name in expected if name not in names]
    assert not missing, f"the wheel lacks {missing} (pyproject.toml package-data, setup.py)"


def test_the_wheel_holds_the_core_package_data(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    package = REPO / "backend"
    data = [
        p.relative_to(package).as_posix()
        for p in (package / "exotune").rglob("*")
        if p.is_file() and p.suffix not in {".py", ".pyc"} and "__pycache__" not in p.parts
    ]
    assert data  # normative curves, presets, report templates
    missing = [name for name in data if name not in names]
    assert not missing, f"the wheel lacks {missing} (pyproject.toml package-data)"


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel installed into a folder of its own (no dependencies: those of the venv)."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
         str(wheel)],
        check=True, capture_output=True,
    )  # fmt: skip
    return target


def _probe(installed: Path, code: str, cwd: Path) -> list[str]:
    """What ``code`` prints, run with only the installed wheel on the path (not the repo)."""
    result = subprocess.run(
        [sys.executable, "-c", code],
        env={"PYTHONPATH": str(installed), "PATH": "/usr/bin:/bin"},
        check=True, capture_output=True, text=True, cwd=cwd,
    )  # fmt: skip
    return result.stdout.split()


def test_the_installed_wheel_serves_the_dashboard_and_migrates(
    installed: Path, tmp_path: Path
) -> None:
    probe = (
        "import exotune, exotune.server.frontend as f, exotune.server.db.migrate as m;"
        "print(exotune.__file__); print(f.FRONTEND_DIR / 'index.html');"
        "print(m.alembic_config().get_main_option('script_location')); print(m.head_revision())"
    )
    package, index, migrations, head = _probe(installed, probe, tmp_path)
    assert Path(package).is_relative_to(installed)  # the wheel's copy, not the repository's
    assert Path(index).is_relative_to(installed)
    assert Path(index).is_file()
    assert Path(migrations).is_relative_to(installed)
    assert (Path(migrations) / "env.py").is_file()
    versions = sorted((REPO / "migrations" / "versions").glob("*.py"))
    assert head == versions[-1].name.split("_")[0]


def test_the_installed_wheel_has_the_device_contract_files(installed: Path, tmp_path: Path) -> None:
    """The AsyncAPI document and JSON Schemas the server publishes come from the package."""
    probe = (
        "import json, exotune.server.contract as c;"
        "names = [c.ASYNCAPI_FILE, *c.SCHEMA_FILES.values()];"
        "print(c.__file__); print(sum(len(json.loads(c.published_bytes(n))) > 0 for n in names))"
    )
    module, readable = _probe(installed, probe, tmp_path)
    assert Path(module).is_relative_to(installed)  # the wheel's copy, not the repository's
    from exotune.server.contract import SCHEMA_FILES

    assert int(readable) == len(SCHEMA_FILES) + 1
