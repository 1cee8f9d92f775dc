"""Signed threshold documents: canonical bytes, signing, and the checks a device makes.

Shared by the server (which signs) and the device client (which verifies), so both
compute the same bytes. The format is in docs/device-channel.md, section 1.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from ..core.types import ThresholdSet

FORMAT = "exotune.threshold-document/1"
FIELDS = (
    "format",
    "subject_code",
    "device_serial",
    "exo_model",
    "version",
    "threshold_set_id",
    "thresholds",
    "thr_band_deg",
    "detector",
    "approved_by",
    "approved_at",
    "meaning",
    "issued_at",
    "key_id",
)


#: Signed by the server since issue 17's review (H1): the subject's database id, which a device
#: orders documents by (a code can be renamed and reused by another subject). Documents from
#: before it lack the key; a device accepts them (ordered by code) until it has held one with it.
SUBJECT_ID = "subject_id"

#: A document signed for one exploration trial only carries ``scope`` (issue 19, item 4;
#: docs/device-channel.md, section 4): ``{"single_trial": {"grant_id", "trial_id",
#: "session_id", "not_after", "max_duration_s"}}``. :func:`verify` refuses it (it is never the
#: device's threshold set, nor last-known-good); :func:`verify_single_trial` checks it.
SCOPE = "scope"
SINGLE_TRIAL = "single_trial"
MAX_DURATION_RANGE_S = (10, 900)

#: The version of a document that holds the exoskeleton's Table I defaults: what a device runs
#: for a subject with no approved set (so it never keeps another subject's set).
DEFAULTS_VERSION = 0


class DocumentRejected(ValueError):
    """A threshold document that must not be applied; the message says why."""


def canonical_bytes(document: Mapping[str, Any], *, with_signature: bool = False) -> bytes:
    """The bytes that are signed: sorted keys, no spaces, ASCII, no NaN."""
    body = {k: v for k, v in document.items() if with_signature or k != "signature"}
    text = json.dumps(
        body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return text.encode("ascii")


def document_hash(document: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of the canonical document, signature included: what a device reports."""
    return hashlib.sha256(canonical_bytes(document, with_signature=True)).hexdigest()


def raw_public_key(key: Ed25519PublicKey) -> bytes:
    """The 32 raw bytes of an Ed25519 public key."""
    return key.public_bytes(Encoding.Raw, PublicFormat.Raw)


def key_id(key: Ed25519PublicKey) -> str:
    """First 16 hex digits of the SHA-256 of the raw public key."""
    return hashlib.sha256(raw_public_key(key)).hexdigest()[:16]


def public_key_from_base64(text: str) -> Ed25519PublicKey:
    """The public key from its base64 raw form (``GET /device/signing-key``'s ``public_key``)."""
    try:
        raw = base64.b64decode(text, validate=True)
        return Ed25519PublicKey.from_public_bytes(raw)
    except (binascii.Error, ValueError) as exc:
        raise ValueError(f"not a base64 Ed25519 public key: {exc}") from None


def sign(document: Mapping[str, Any], key: Ed25519PrivateKey) -> dict[str, Any]:
    """The document with ``key_id`` set and its ``signature`` added (server side)."""
    body = {k: v for k, v in document.items() if k != "signature"}
    body["key_id"] = key_id(key.public_key())
    missing = [name for name in FIELDS if name not in body]
    if missing:
        raise ValueError(f"a threshold document needs {missing}")
    signature = key.sign(canonical_bytes(body))
    return body | {"signature": base64.b64encode(signature).decode("ascii")}


@dataclass(frozen=True)
class Accepted:
    """A document that passed every check, with its parsed thresholds."""

    document: dict[str, Any]
    thresholds: ThresholdSet
    version: int
    hash: str


def verify(
    document: Any,
    *,
    public_key: Ed25519PublicKey,
    device_serial: str,
    exo_model: str,
) -> Accepted:
    """Check a document as a device must before applying it; raise ``DocumentRejected``.

    Checks, in order: shape and format, ``key_id`` and signature, the device serial, the
    exoskeleton model, and that every threshold parses and lies inside Ω. Whether the
    version is newer than the applied one is the caller's check (it knows that version).
    A single-trial document (``scope``) is refused: it is checked by :func:`verify_single_trial`.
    """
    accepted = _verify_any(
        document, public_key=public_key, device_serial=device_serial, exo_model=exo_model
    )
    if SCOPE in accepted.document:
        raise DocumentRejected(
            "a single-trial (exploration) document cannot be the device's threshold set"
        )
    return accepted


def _verify_any(
    document: Any,
    *,
    public_key: Ed25519PublicKey,
    device_serial: str,
    exo_model: str,
) -> Accepted:
    if not isinstance(document, Mapping):
        raise DocumentRejected("the threshold document is not a JSON object")
    if document.get("format") != FORMAT:
        raise DocumentRejected(f"unknown document format {document.get('format')!r}")
    missing = [name for name in (*FIELDS, "signature") if name not in document]
    if missing:
        raise DocumentRejected(f"the threshold document lacks {missing}")
    if document["key_id"] != key_id(public_key):
        raise DocumentRejected(
            f"signed with key {document['key_id']!r}, not with this device's pinned server key "
            f"{key_id(public_key)!r}"
        )
    try:
        signature = base64.b64decode(str(document["signature"]), validate=True)
        public_key.verify(signature, canonical_bytes(document))
    except (binascii.Error, ValueError, InvalidSignature):
        raise DocumentRejected("the signature does not verify: the document was altered") from None
    if document["device_serial"] != device_serial:
        raise DocumentRejected(
            f"the document is for device {document['device_serial']!r}, not {device_serial!r}"
        )
    if document["exo_model"] != exo_model:
        raise DocumentRejected(
            f"the document is for a {document['exo_model']!r} exoskeleton, not {exo_model!r}"
        )
    subject_id = document.get(SUBJECT_ID)
    if SUBJECT_ID in document and (
        isinstance(subject_id, bool) or not isinstance(subject_id, int) or subject_id < 1
    ):
        raise DocumentRejected(f"subject_id must be an integer ≥ 1, not {subject_id!r}")
    version = document["version"]
    if isinstance(version, bool) or not isinstance(version, int) or version < DEFAULTS_VERSION:
        raise DocumentRejected(f"version must be an integer ≥ 0, not {version!r}")
    try:
        thresholds = ThresholdSet.from_dict(document).validate()
    except ValueError as exc:
        raise DocumentRejected(f"the thresholds are not acceptable: {exc}") from None
    if version == DEFAULTS_VERSION:
        _check_defaults(document, thresholds, exo_model)
    return Accepted(dict(document), thresholds, version, document_hash(document))


def _check_defaults(document: Mapping[str, Any], thresholds: ThresholdSet, exo_model: str) -> None:
    """A version-0 document must be the exoskeleton's defaults, and no approved set."""
    if document["threshold_set_id"] is not None:
        raise DocumentRejected("a version-0 document names no threshold set (it holds defaults)")
    if thresholds != ThresholdSet.default(exo_model):
        raise DocumentRejected(
            f"a version-0 document must hold the {exo_model} Table I defaults, and this one "
            "holds other values"
        )


@dataclass(frozen=True)
class SingleTrial:
    """A verified single-trial document: the document and its signed scope."""

    accepted: Accepted
    grant_id: int
    trial_id: int
    session_id: int
    not_after_s: float  # UNIX seconds, server time
    max_duration_s: float


def _positive_int(scope: Mapping[str, Any], name: str) -> int:
    value = scope.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise DocumentRejected(f"the single-trial scope's {name} must be an integer ≥ 1")
    return value


def verify_single_trial(
    document: Any,
    *,
    public_key: Ed25519PublicKey,
    device_serial: str,
    exo_model: str,
) -> SingleTrial:
    """Check a single-trial (exploration) document: every check of :func:`verify`, and its scope.

    The scope is signed with the rest; it must name a trial, a session, ``not_after`` (an ISO
    time with a zone) and ``max_duration_s`` in [10, 900] s. Whether it is for the trial the
    device records, and still in time, is the applier's check (it knows the trial and clock).
    Version 0 (the defaults) is never explored.
    """
    accepted = _verify_any(
        document, public_key=public_key, device_serial=device_serial, exo_model=exo_model
    )
    scope = accepted.document.get(SCOPE)
    single = scope.get(SINGLE_TRIAL) if isinstance(scope, Mapping) else None
    if not isinstance(single, Mapping):
        raise DocumentRejected("the document has no single-trial scope")
    if accepted.version == DEFAULTS_VERSION or accepted.document.get("threshold_set_id") is None:
        raise DocumentRejected("a single-trial document names a proposed threshold set")
    duration = single.get("max_duration_s")
    low, high = MAX_DURATION_RANGE_S
    if isinstance(duration, bool) or not isinstance(duration, int) or not low <= duration <= high:
        raise DocumentRejected(
            f"the single-trial scope's max_duration_s must be an integer in [{low}, {high}] s"
        )
    try:
        not_after = datetime.fromisoformat(str(single.get("not_after")))
    except ValueError:
        raise DocumentRejected("the single-trial scope's not_after is not an ISO time") from None
    if not_after.tzinfo is None:
        raise DocumentRejected("the single-trial scope's not_after has no time zone")
    return SingleTrial(
        accepted,
        grant_id=_positive_int(single, "grant_id"),
        trial_id=_positive_int(single, "trial_id"),
        session_id=_positive_int(single, "session_id"),
        not_after_s=not_after.timestamp(),
        max_duration_s=float(duration),
    )
