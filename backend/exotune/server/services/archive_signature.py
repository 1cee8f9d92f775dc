"""A detached Ed25519 signature over a subject zip's manifest (``manifest.sig``).

The manifest lists the SHA-256 of every other file of the zip, so a signature over its
exact bytes covers the whole zip. ``exotune export`` signs with the exporting server's key
(the one that signs threshold documents, services/signing.py). ``exotune import`` checks
the signature only against a key it is given (``--trusted-key``, the exporter's public
key): a zip cannot vouch for itself, so a signature checked against a key the zip names
would prove nothing. Without a trusted key the import goes on and records that the zip
was not verified; with one, a zip that is unsigned, signed with another key or changed
after signing is refused.

What a verified signature proves: the zip is, byte for byte, what the server holding that
key exported. It does not make an imported threshold set approved (they always arrive
proposed, services/archive_sets.py), and it says nothing about the exporting server's
own data being right.
"""

from __future__ import annotations

import base64
import binascii
import json
from dataclasses import dataclass
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from ...device.document import key_id
from ..errors import InvalidInputError
from .signing import SigningKey

SIGNATURE = "manifest.sig"
FORMAT = "exotune-manifest-signature/1"


def sign_manifest(manifest: bytes, key: SigningKey) -> bytes:
    """The ``manifest.sig`` document: key id and the signature of the manifest's bytes."""
    signature = key.private_key.sign(manifest)
    document = {
        "format": FORMAT,
        "algorithm": "Ed25519",
        "key_id": key.key_id,
        "signature": base64.b64encode(signature).decode("ascii"),
    }
    return (json.dumps(document, indent=1, sort_keys=True) + "\n").encode("ascii")


@dataclass(frozen=True)
class SignatureCheck:
    """What the import knows of the zip's origin (recorded in its audit entry)."""

    signed: bool
    key_id: str | None  # the key the zip says signed it
    verified: bool  # checked against the trusted key, and it verified

    def as_dict(self) -> dict[str, Any]:
        """The audit entry's ``signature``."""
        return {"signed": self.signed, "key_id": self.key_id, "verified": self.verified}


def _parsed(signature: bytes) -> tuple[str, bytes]:
    try:
        document = json.loads(signature)
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            raise ValueError("not an exotune manifest signature")
        claimed = str(document["key_id"])
        raw = base64.b64decode(str(document["signature"]), validate=True)
    except (ValueError, KeyError, binascii.Error) as exc:
        raise InvalidInputError(f"{SIGNATURE} is not readable ({exc}).") from None
    if len(claimed) != 16 or any(c not in "0123456789abcdef" for c in claimed):
        raise InvalidInputError(f"{SIGNATURE} names no key id of 16 hex digits.")
    return claimed, raw


def check_signature(
    manifest: bytes, signature: bytes | None, trusted: Ed25519PublicKey | None
) -> SignatureCheck:
    """Verify ``manifest.sig`` with the trusted key; without one, only read which key it names."""
    if signature is None:
        if trusted is not None:
            raise InvalidInputError(
                f"The zip is not signed ({SIGNATURE} is missing) but a trusted key was given: "
                "it cannot be shown to come from that server."
            )
        return SignatureCheck(signed=False, key_id=None, verified=False)
    claimed, raw = _parsed(signature)
    if trusted is None:
        return SignatureCheck(signed=True, key_id=claimed, verified=False)
    expected = key_id(trusted)
    if claimed != expected:
        raise InvalidInputError(
            f"The zip is signed with key {claimed}, not with the trusted key {expected}."
        )
    try:
        trusted.verify(raw, manifest)
    except InvalidSignature:
        raise InvalidInputError(
            "The signature of the manifest does not verify with the trusted key: the zip was "
            "changed after it was signed."
        ) from None
    return SignatureCheck(signed=True, key_id=claimed, verified=True)
