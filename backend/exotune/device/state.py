"""The device's state directory: the pinned server key and the last-known-good document.

Files (all written atomically: a temporary file in the same directory, fsync, rename,
fsync of the directory, so a power cut leaves the old file or the new one, never half):

- ``server-key.pem``: the server's Ed25519 public key, pinned at provisioning
  (``--server-key FILE``) or on first contact (trust on first use).
- ``last-known-good.json``: the last accepted threshold document, exactly as signed.
- ``spool.sqlite``: the upload spool (:mod:`exotune.device.spool`).
- ``twin.json``: the recording trial last seen in the twin and the last clock offset, so
  that after a reboot with the server unreachable the device goes on spooling that trial
  (if it was stopped meanwhile, the server answers 409 and the chunks are dead-lettered,
  still on the device). Not security relevant: a bad file is ignored.

On start the last-known-good document is loaded and verified again like any document from
the network. **Policy** when it does not verify (a truncated write cannot happen, so this
means corruption or tampering): the file is moved aside to
``last-known-good.rejected-<UTC time>.json`` (kept, never deleted), the reason is reported
to the server as a rejection, and the device runs on the Table I defaults of its
exoskeleton until the server's current document arrives and verifies. Defaults rather than
any older set: the defaults are the one set that needs no trust in the state directory.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import (
    Encoding,
    PublicFormat,
    load_pem_public_key,
)

from .document import Accepted, DocumentRejected, public_key_from_base64, verify

LKG_NAME = "last-known-good.json"
KEY_NAME = "server-key.pem"
SPOOL_NAME = "spool.sqlite"
TWIN_NAME = "twin.json"


def write_atomically(path: Path, data: bytes, *, mode: int = 0o600) -> None:
    """Replace ``path`` with ``data`` so that a crash leaves the old or the new content."""
    directory = path.parent
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load_public_key(data: bytes) -> Ed25519PublicKey:
    """An Ed25519 public key from PEM, or from the base64 of its 32 raw bytes."""
    text = data.decode("ascii", errors="replace").strip()
    if text.startswith("-----BEGIN"):
        try:
            key = load_pem_public_key(data)
        except ValueError as exc:
            raise ValueError(f"not a PEM public key: {exc}") from None
        if not isinstance(key, Ed25519PublicKey):
            raise ValueError("the server key is not an Ed25519 public key")
        return key
    return public_key_from_base64(text)


def public_key_pem(key: Ed25519PublicKey) -> bytes:
    """The PEM (SubjectPublicKeyInfo) of a public key."""
    return key.public_bytes(Encoding.PEM, PublicFormat.SubjectPublicKeyInfo)


@dataclass(frozen=True)
class LoadedLkg:
    """What was found on start: the verified document, or why the file was refused."""

    accepted: Accepted | None
    problem: str | None = None
    quarantined_to: Path | None = None
    version: int | None = None


class StateDir:
    """The files of one device's state directory (created if absent, mode 0700)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True, mode=0o700)

    @property
    def lkg_path(self) -> Path:
        """The last-known-good document."""
        return self.path / LKG_NAME

    @property
    def key_path(self) -> Path:
        """The pinned server key."""
        return self.path / KEY_NAME

    @property
    def spool_path(self) -> Path:
        """The upload spool."""
        return self.path / SPOOL_NAME

    # ----- the pinned key -------------------------------------------------------------

    def pinned_key(self) -> Ed25519PublicKey | None:
        """The pinned server key, or None when none is pinned yet."""
        try:
            data = self.key_path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            return load_public_key(data)
        except ValueError as exc:
            raise ValueError(f"{self.key_path}: {exc}") from None

    def pin_key(self, key: Ed25519PublicKey) -> None:
        """Pin the server key (atomically)."""
        write_atomically(self.key_path, public_key_pem(key), mode=0o644)

    @property
    def twin_path(self) -> Path:
        """The remembered recording trial and clock offset."""
        return self.path / TWIN_NAME

    # ----- the remembered twin ----------------------------------------------------------

    def save_twin(self, data: dict[str, Any]) -> None:
        """Remember the recording trial and clock offset (atomically)."""
        write_atomically(self.twin_path, json.dumps(data, sort_keys=True).encode("ascii"))

    def load_twin(self) -> dict[str, Any]:
        """What ``save_twin`` wrote, or ``{}`` when absent or unreadable."""
        try:
            data = json.loads(self.twin_path.read_bytes())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return {}
        return data if isinstance(data, dict) else {}

    # ----- last-known-good ------------------------------------------------------------

    def save_lkg(self, document: dict[str, Any]) -> None:
        """Write an accepted document as last-known-good (atomically, before it is applied)."""
        text = json.dumps(document, sort_keys=True, indent=1, allow_nan=False)
        write_atomically(self.lkg_path, text.encode("ascii"))

    def load_lkg(
        self, *, public_key: Ed25519PublicKey | None, device_serial: str, exo_model: str
    ) -> LoadedLkg:
        """Load and re-verify last-known-good; a refused file is moved aside (see module)."""
        try:
            raw = self.lkg_path.read_bytes()
        except FileNotFoundError:
            return LoadedLkg(None)
        if public_key is None:  # kept as it is: it is verified once a key is pinned
            return LoadedLkg(None, "no server key is pinned yet to verify last-known-good")
        version: int | None = None
        try:
            try:
                document = json.loads(raw)
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise DocumentRejected(f"it is not valid JSON ({exc})") from None
            if isinstance(document, dict) and isinstance(document.get("version"), int):
                version = int(document["version"])
            accepted = verify(
                document, public_key=public_key, device_serial=device_serial, exo_model=exo_model
            )
        except DocumentRejected as exc:
            stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
            aside = self.path / f"last-known-good.rejected-{stamp}.json"
            os.replace(self.lkg_path, aside)
            problem = f"the stored last-known-good document was refused: {exc}"
            return LoadedLkg(None, problem, aside, version)
        return LoadedLkg(accepted)
