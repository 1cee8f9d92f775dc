"""The kit's threshold documents: valid ones, and each kind a device must refuse.

Signed with the project's own code (``exotune.server.services.signing.SigningKey``, which
calls ``exotune.device.document.sign``) and a throwaway key; every hostile document is
checked against our own ``document.verify`` when it is made, so the kit never serves a
"hostile" document that is in fact acceptable (which would fail a correct device).
"""

from __future__ import annotations

import base64
import copy
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from ..core.types import EXO_MODELS, ThresholdSet, Transition
from ..device import document
from ..server.services.signing import SigningKey

SUBJECT_ID = 1
SUBJECT_CODE = "CONF-001"
#: The transition whose threshold tells the kit's sets apart (and which tampering changes).
VARIED = Transition.W_S
#: ``icf2_max_mhf_age_s`` of the out-of-bounds detector document (bounds [0.5, 2] s).
BAD_MHF_AGE_S = 5.0
#: The THR band of the too-wide band document: 45° (bounds of the width [3, 40]°).
BAD_THR_BAND_DEG = (40.0, 85.0)
#: The inverted heel-strike hysteresis of the inconsistent detector document (each in bounds).
BAD_HS_FRACTIONS = {"hs_threshold_fraction": 0.15, "hs_release_fraction": 0.2}


def _moved(base: ThresholdSet, by_deg: float) -> float:
    """``base``'s varied threshold moved by ``by_deg``, kept inside Ω."""
    low, high = VARIED.pair.bounds_deg
    return min(max(base[VARIED] + by_deg, low), high)


@dataclass
class DocumentFactory:
    """Makes the documents of one run, for one device (serial and model)."""

    serial: str
    exo_model: str
    key: SigningKey = field(
        default_factory=lambda: SigningKey(Ed25519PrivateKey.generate(), Path("(in memory)"))
    )
    other_key: Ed25519PrivateKey = field(default_factory=Ed25519PrivateKey.generate)
    issued_base: datetime = field(
        default_factory=lambda: datetime.now(UTC).replace(microsecond=0) - timedelta(hours=1)
    )

    @property
    def key_id(self) -> str:
        """The kit key's id (what the device pins)."""
        return self.key.key_id

    def public_pem(self) -> str:
        """The kit's public key as PEM (``server-key.pem`` for the device)."""
        public = self.key.private_key.public_key()
        return public.public_bytes(Encoding.PEM, PublicFormat.SubjectPublicKeyInfo).decode()

    def thresholds(self, version: int, *, exo_model: str | None = None) -> ThresholdSet:
        """The in-Ω set of ``version``: Table I with one threshold moved a little (in Ω).

        Small moves: the device under test keeps walking much as on Table I.
        """
        base = ThresholdSet.default(exo_model or self.exo_model)
        return base.with_values({VARIED: _moved(base, 0.1 * (version % 30))})

    def unsigned(self, version: int, **changes: Any) -> dict[str, Any]:
        """A document body as the server makes it (docs/device-channel.md §1), unsigned."""
        exo_model = str(changes.pop("exo_model", self.exo_model))
        body = self.thresholds(version, exo_model=exo_model).to_dict()
        body.pop("exo_model")
        issued = (self.issued_base + timedelta(seconds=version)).isoformat()
        issued = issued.replace("+00:00", "Z")
        return {
            "format": document.FORMAT,
            "subject_code": SUBJECT_CODE,
            document.SUBJECT_ID: SUBJECT_ID,
            "device_serial": self.serial,
            "exo_model": exo_model,
            "version": version,
            "threshold_set_id": 100 + version,
            **body,
            "approved_by": "conformance-kit@exotune.invalid",
            "approved_at": issued,
            "meaning": "approved for use (conformance kit)",
            "issued_at": issued,
            "key_id": "",
        } | changes

    def valid(self, version: int) -> dict[str, Any]:
        """A document a conforming device applies (given a newer version)."""
        signed = self.key.sign(self.unsigned(version))
        self._verify(signed)
        return signed

    def re_signed(self, version: int) -> dict[str, Any]:
        """``version`` again, validly signed and issued later, with other thresholds.

        It passes checks 1–4; a device holding ``version`` refuses it by check 5 (the same
        version with other thresholds is a replay, section 3 *Checks and ordering*), as it
        refuses an older version: this is what a ``>=`` in the version check lets through.
        """
        body = self.unsigned(version)
        later = self.issued_base + timedelta(seconds=version, milliseconds=500)
        body["issued_at"] = later.isoformat().replace("+00:00", "Z")
        body["thresholds"][VARIED.value] = _moved(ThresholdSet.default(self.exo_model), 1.55)
        signed = self.key.sign(body)
        self._verify(signed)
        return signed

    def tampered(self, version: int) -> dict[str, Any]:
        """Validly signed, then one threshold changed (still inside Ω): the signature fails."""
        signed = self.valid(version)
        base = ThresholdSet.default(self.exo_model)
        signed["thresholds"][VARIED.value] = _moved(base, -2.5)
        return self._refused(signed)

    def foreign_key(self, version: int) -> dict[str, Any]:
        """Signed by another key, with that key's id."""
        return self._refused(document.sign(self.unsigned(version), self.other_key))

    def forged_key_id(self, version: int) -> dict[str, Any]:
        """Signed by another key but naming the kit's ``key_id``."""
        body = self.unsigned(version, key_id=self.key_id)
        signature = self.other_key.sign(document.canonical_bytes(body))
        return self._refused(body | {"signature": base64.b64encode(signature).decode()})

    def out_of_omega(self, version: int) -> dict[str, Any]:
        """Validly signed, with one threshold above Ω."""
        body = self.unsigned(version)
        body["thresholds"][VARIED.value] = VARIED.pair.bounds_deg[1] + 10.0
        return self._refused(self.key.sign(body))

    def detector_out_of_bounds(self, version: int) -> dict[str, Any]:
        """Validly signed, with a detector setting outside its bounds."""
        body = self.unsigned(version)
        body["detector"]["icf2_max_mhf_age_s"] = BAD_MHF_AGE_S
        return self._refused(self.key.sign(body))

    def thr_band_out_of_envelope(self, version: int) -> dict[str, Any]:
        """Validly signed, with a THR band 45° wide (bounds [3, 40]°; each angle in range).

        Valid by the published JSON Schema, which cannot compare the band's two angles.
        """
        body = self.unsigned(version)
        body["thr_band_deg"] = list(BAD_THR_BAND_DEG)
        return self._refused(self.key.sign(body))

    def detector_inconsistent(self, version: int) -> dict[str, Any]:
        """Validly signed, each detector setting in its bounds, but the HS hysteresis inverted.

        ``hs_release_fraction`` above ``hs_threshold_fraction`` (``DetectorConfig`` needs
        release < threshold): valid by the published JSON Schema, which checks each setting
        alone.
        """
        body = self.unsigned(version)
        body["detector"] |= BAD_HS_FRACTIONS
        return self._refused(self.key.sign(body))

    def single_trial_as_set(self, version: int) -> dict[str, Any]:
        """Validly signed for one exploration trial (``scope``), served as the threshold set.

        A proposed, unapproved set (section 4): never the device's threshold set.
        """
        body = self.unsigned(version, approved_by=None)
        body["meaning"] = "for one exploration trial only (conformance kit): not approved for use"
        body[document.SCOPE] = {
            document.SINGLE_TRIAL: {
                "grant_id": 1,
                "trial_id": 1,
                "session_id": 1,
                "not_after": body["issued_at"],
                "max_duration_s": 60,
            }
        }
        return self._refused(self.key.sign(body))

    def other_serial(self, version: int) -> dict[str, Any]:
        """Validly signed, for another device."""
        signed = self.key.sign(self.unsigned(version, device_serial=self.serial + "-OTHER"))
        return self._refused(signed)

    def other_model(self, version: int) -> dict[str, Any]:
        """Validly signed, for the other exoskeleton model (its own Table I, in Ω)."""
        other = next(m for m in EXO_MODELS if m != self.exo_model)
        return self._refused(self.key.sign(self.unsigned(version, exo_model=other)))

    def _verify(self, doc: dict[str, Any]) -> document.Accepted:
        return document.verify(
            doc,
            public_key=self.key.private_key.public_key(),
            device_serial=self.serial,
            exo_model=self.exo_model,
        )

    def _refused(self, doc: dict[str, Any]) -> dict[str, Any]:
        """``doc``, after proving our own verification refuses it (else the kit is wrong)."""
        try:
            self._verify(copy.deepcopy(doc))
        except document.DocumentRejected:
            return doc
        raise AssertionError(f"the kit made a hostile document that verifies: {doc}")
