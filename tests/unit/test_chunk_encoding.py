"""The stored payload and content hash of a chunk (services/chunks.py), against their formulas.

A device's chunks are stored as zlib's stored blocks (no compression: ``DEVICE_LEVEL``), an
imported trial's compressed; both are one zlib stream of the float32 columns in payload
order, and the hash of the values does not depend on how the payload was compressed.
"""

from __future__ import annotations

import hashlib
import struct
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from exotune.server.services import chunks
from exotune.server.services.chunks import DEVICE_LEVEL, IMPORT_LEVEL

_FLOATS = st.floats(-1e6, 1e6, width=32)


@st.composite
def _columns(draw: st.DrawFn) -> dict[str, np.ndarray]:
    n = draw(st.integers(1, 300))
    names = ["thigh_angle_deg", "grf"] + draw(
        st.lists(st.sampled_from(chunks.OPTIONAL), unique=True, max_size=3)
    )
    shuffled = draw(st.permutations(names))  # the payload order is COLUMN_ORDER's, not theirs
    return {name: draw(hnp.arrays(np.float32, n, elements=_FLOATS)) for name in shuffled}


def _formula(t0_s: float, rate: float, columns: dict[str, np.ndarray]) -> tuple[bytes, str]:
    """The payload's bytes and the hash, as the module docstring spells them."""
    names = [n for n in chunks.COLUMN_ORDER if n in columns]
    raw = b"".join(columns[n].astype("<f4").tobytes() for n in names)
    n = len(columns[names[0]])
    digest = hashlib.sha256(b"exotune-chunk-1")
    digest.update(struct.pack("<ddI", t0_s, rate, n) + ",".join(names).encode("ascii") + raw)
    return raw, digest.hexdigest()


@settings(max_examples=60, deadline=None)
@given(_columns(), st.floats(0, 2e9), st.floats(1.0, 2000.0))
def test_payload_and_hash_follow_the_formula_at_either_level(
    columns: dict[str, np.ndarray], t0_s: float, rate: float
) -> None:
    raw, expected_hash = _formula(t0_s, rate, columns)
    stored, stored_hash = chunks.encode_chunk(
        columns, t0_s=t0_s, sample_rate_hz=rate, level=DEVICE_LEVEL
    )
    imported, imported_hash = chunks.encode_chunk(
        columns, t0_s=t0_s, sample_rate_hz=rate, level=IMPORT_LEVEL
    )
    assert zlib.decompress(stored) == raw == zlib.decompress(imported)
    assert stored_hash == imported_hash == expected_hash
    assert chunks.content_hash(t0_s, rate, columns) == expected_hash
    # Stored blocks: the bytes themselves behind zlib's header (2), a block header (5 per
    # 64 KiB) and the checksum (4); nothing compressed.
    assert len(stored) == len(raw) + 2 + 5 * (len(raw) // 65535 + 1) + 4
    assert raw in stored


def test_a_stored_device_chunk_decodes_to_its_values() -> None:
    angle = np.linspace(-10, 60, 50, dtype=np.float32)
    grf = np.full(50, 0.7, dtype=np.float32)
    payload, _ = chunks.encode_chunk(
        {"grf": grf, "thigh_angle_deg": angle}, t0_s=5.0, sample_rate_hz=500.0, level=DEVICE_LEVEL
    )

    row = SimpleNamespace(
        t0_s=5.0, sample_rate_hz=500.0, n_samples=50, columns=["thigh_angle_deg", "grf"]
    )
    row.payload = payload
    decoded = chunks.decode_chunk(row)
    assert np.array_equal(decoded["thigh_angle_deg"], angle)
    assert np.array_equal(decoded["grf"], grf)
    assert np.allclose(decoded["time_s"], 5.0 + np.arange(50) / 500.0)


DOCS_API = Path(__file__).parents[2] / "docs" / "api.md"


def test_the_documented_exo1_example_decodes_to_its_values_and_hash() -> None:
    """docs/api.md's worked example of the binary body, byte for byte (issue 22)."""
    text = DOCS_API.read_text(encoding="utf-8")
    block = text.split("<!-- exo1-example:", 1)[1].split("```text\n", 1)[1].split("```", 1)[0]
    rows = block.splitlines()[1:]  # below the heading row
    hex_bytes: list[bytes] = []
    for row in rows:
        offset, rest = row.split(maxsplit=1)
        assert int(offset) == sum(len(b) for b in hex_bytes)  # the offsets add up
        hex_bytes.append(bytes.fromhex(rest[:27]))
    body = b"".join(hex_bytes)
    assert len(body) == 51
    chunk = chunks.from_binary(body)
    assert (chunk.t0_s, chunk.sample_rate_hz, chunk.n_samples) == (12.5, 100.0, 2)
    assert chunk.columns["thigh_angle_deg"].tolist() == [10.0, 12.5]
    assert chunk.columns["grf"].tolist() == [0.0, 1.0]
    assert chunk.columns["thigh_velocity_deg_s"].tolist() == [250.0, -50.0]
    assert chunk.columns["fsm_mode"].tolist() == [0.0, 2.0]
    digest = chunks.content_hash(chunk.t0_s, chunk.sample_rate_hz, chunk.columns)
    assert f"is `{digest}`" in text
