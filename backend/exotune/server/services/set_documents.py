"""The fields of a threshold document a device is served, before it is signed.

One place for what every served document holds (docs/device-channel.md section 1): the
approved set's (services/twin.py), the Table I defaults' (also twin.py) and a single-trial
exploration grant's (services/exploration.py). What differs between them (who approved, what
it means, when it is issued, a scope) is given by the caller.
"""

from __future__ import annotations

from typing import Any

from ...core.types import ThresholdSet
from ...device import document as documents
from ..db.models import DeviceRow, SubjectRow


def fitting(document: dict[str, Any], device: DeviceRow) -> ThresholdSet:
    """The stored set, checked again against Ω and the device's exoskeleton; ValueError if not."""
    thresholds = ThresholdSet.from_dict(document).validate()
    if thresholds.exo_model != device.exo_model:
        raise ValueError(
            f"the set is for a {thresholds.exo_model!r} exoskeleton but device {device.serial} "
            f"is a {device.exo_model!r} one"
        )
    return thresholds


def unsigned(
    *,
    subject: SubjectRow,
    device: DeviceRow,
    version: int,
    set_id: int | None,
    thresholds: ThresholdSet,
    approved_by: str | None,
    approved_at: str | None,
    meaning: str,
    issued_at: str,
) -> dict[str, Any]:
    """The document to sign for ``device``: the subject, the set and the signer's statement."""
    return {
        "format": documents.FORMAT,
        "subject_code": subject.code,
        "subject_id": subject.id,
        "device_serial": device.serial,
        "version": version,
        "threshold_set_id": set_id,
        **thresholds.to_dict(),  # exo_model, thresholds, thr_band_deg, detector
        "approved_by": approved_by,
        "approved_at": approved_at,
        "meaning": meaning,
        "issued_at": issued_at,
    }
