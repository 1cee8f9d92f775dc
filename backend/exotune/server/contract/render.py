"""The published files as the code writes them now, and writing them (``python -m …contract``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from . import ASYNCAPI_FILE, PUBLISHED, SCHEMA_FILES, asyncapi, schemas


def _bytes(document: Any) -> bytes:
    """One file's text: indented, keys in the order the code writes them, a final newline."""
    return (json.dumps(document, indent=2, ensure_ascii=False, allow_nan=False) + "\n").encode()


def rendered() -> dict[str, bytes]:
    """Every published file (name in ``published/`` → bytes), from the code."""
    files = {SCHEMA_FILES[name]: _bytes(build()) for name, build in schemas.BUILDERS.items()}
    files[ASYNCAPI_FILE] = _bytes(asyncapi.document())
    return files


def folder() -> Path:
    """The source folder of the published files (beside this module)."""
    return Path(__file__).parent / PUBLISHED


def write(target: Path | None = None) -> list[Path]:
    """Write every published file into ``target`` (default: the package's); return the paths."""
    where = target or folder()
    where.mkdir(parents=True, exist_ok=True)
    written = []
    for name, data in rendered().items():
        path = where / name
        path.write_bytes(data)
        written.append(path)
    return written
