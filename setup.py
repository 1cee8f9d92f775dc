"""The package list: every package under backend/, plus the top-level frontend/ and migrations/.

Everything else is in pyproject.toml. A package search there cannot reach the two folders that
live outside backend/ (``package-dir`` maps them to exotune.frontend and exotune.migrations), so
they are searched here; their subfolders are packages too, which is how setuptools ships data.
"""

from setuptools import find_namespace_packages, setup


def _under(folder: str, package: str) -> list[str]:
    """``package`` and every folder below ``folder``, named as subpackages of ``package``."""
    below = find_namespace_packages(folder, exclude=["*__pycache__*"])
    return [package, *(f"{package}.{name}" for name in below)]


setup(
    packages=[
        *find_namespace_packages("backend", include=["exotune", "exotune.*"]),
        *_under("frontend", "exotune.frontend"),
        *_under("migrations", "exotune.migrations"),
    ]
)
