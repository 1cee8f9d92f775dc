"""``python -m exotune.server.contract``: write the published files from the code."""

from __future__ import annotations

import sys

from .render import write

if __name__ == "__main__":
    for path in write():
        sys.stdout.write(f"wrote {path}\n")
