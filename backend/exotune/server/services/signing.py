"""The server's Ed25519 signing key: loaded from a PEM file, generated on first start.

First starts may race (several workers of one deployment starting together), and two
keys would leave devices pinned to the loser's key. So a new key is written to a private
temporary file in the key's directory (mode 0600, fsync) and then *hard-linked* to the
final name: unlike ``rename``, ``link`` fails when the name exists, so exactly one key
wins and every other starter loads that one. The final name only ever appears with its
whole content on disk, so a reader never sees a partial key.
"""

from __future__ import annotations

import base64
import logging
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import (
    Encoding,
    NoEncryption,
    PrivateFormat,
    PublicFormat,
    load_pem_private_key,
)

from ...device import document

log = logging.getLogger(__name__)


class SigningKeyError(RuntimeError):
    """The signing key file cannot be used (not Ed25519, not PEM, cannot be created)."""


@dataclass(frozen=True)
class SigningKey:
    """The private key that signs threshold documents, and where it came from."""

    private_key: Ed25519PrivateKey
    path: Path

    @property
    def key_id(self) -> str:
        """First 16 hex digits of the SHA-256 of the raw public key."""
        return document.key_id(self.private_key.public_key())

    def public_info(self) -> dict[str, str]:
        """What ``GET /device/signing-key`` serves: algorithm, key id, raw and PEM public key."""
        public = self.private_key.public_key()
        pem = public.public_bytes(Encoding.PEM, PublicFormat.SubjectPublicKeyInfo)
        return {
            "algorithm": "Ed25519",
            "key_id": self.key_id,
            "public_key": base64.b64encode(document.raw_public_key(public)).decode("ascii"),
            "pem": pem.decode("ascii"),
        }

    def sign(self, unsigned: dict[str, Any]) -> dict[str, Any]:
        """The document with ``key_id`` and ``signature`` (``exotune.device.document.sign``)."""
        return document.sign(unsigned, self.private_key)


def load_or_create(path: Path) -> SigningKey:
    """Load the key at ``path``; generate it first (mode 0600) if the file does not exist."""
    try:
        return _load(path)
    except FileNotFoundError:
        pass
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    if _create(path):
        log.warning("generated a new threshold-document signing key: %s", path)
    return _load(path)


def _load(path: Path) -> SigningKey:
    data = path.read_bytes()
    if path.stat().st_mode & 0o077:
        log.warning("the signing key %s is readable by other users; chmod 600 it", path)
    try:
        key = load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise SigningKeyError(f"{path} is not an unencrypted PEM private key: {exc}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningKeyError(
            f"{path} holds a {type(key).__name__}; threshold documents are signed with Ed25519 "
            "(openssl genpkey -algorithm ed25519 -out FILE)"
        )
    return SigningKey(key, path)


def _create(path: Path) -> bool:
    """Write a new key to ``path`` unless the name exists; True if this call created it."""
    pem = Ed25519PrivateKey.generate().private_bytes(
        Encoding.PEM, PrivateFormat.PKCS8, NoEncryption()
    )
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp")
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(pem)
            file.flush()
            os.fsync(file.fileno())
        try:
            os.link(temporary, path)
        except FileExistsError:
            return False  # another process created it first: use that one
        except OSError as exc:
            raise SigningKeyError(
                f"cannot create the signing key {path} ({exc}); create it yourself with "
                "`openssl genpkey -algorithm ed25519 -out FILE` and chmod 600 it"
            ) from None
    finally:
        temporary.unlink(missing_ok=True)
    _fsync_directory(path.parent)
    return True


def _fsync_directory(directory: Path) -> None:
    # The new directory entry must survive a power loss too (POSIX; no-op elsewhere).
    if not hasattr(os, "O_DIRECTORY"):
        return
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
