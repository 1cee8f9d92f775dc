"""The checks' results, and the judgements made from a trial's chunks (C7, C8, C9).

Pure functions over what the kit recorded (:mod:`.wire`): they see only the wire — the
device's reports, its chunk uploads and what they carry — never the device's insides.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from ..core.events import grf_reference_level
from ..core.types import MODES, DetectorConfig, Mode
from .wire import Fault, Report, StoredChunk, Upload


class Status(StrEnum):
    """A check's verdict."""

    PASS = "PASS"
    FAIL = "FAIL"
    SKIP = "SKIP"


TITLES = {
    "C1": "applies a valid signed document and reports its exact hash",
    "C2": "refuses a tampered document (a threshold changed, signature kept)",
    "C3": "refuses a document signed by another key (with its key_id, or the pinned one's)",
    "C4": "refuses a rolled-back document (an older version, and an earlier one replayed)",
    "C5": "refuses an out-of-envelope document (a threshold outside Ω, the THR band, the detector)",
    "C6": "refuses a document for another device serial or exoskeleton model",
    "C7": "puts a new set in force only at a safe moment of its FSM",
    "C8": "re-sends a chunk idempotently after a 503 and after a dropped connection",
    "C9": "reports the document that judged its chunks",
    "C10": "refuses a single-trial (exploration) document as its threshold set",
}


@dataclass
class Check:
    """One check and its verdict."""

    id: str
    title: str
    status: Status = Status.SKIP
    reason: str = "not reached"
    details: dict[str, Any] = field(default_factory=dict)

    def passed(self, reason: str, **details: Any) -> None:
        """Record a pass (unless a part of the check failed already)."""
        if self.status is Status.PASS:
            self.reason = f"{self.reason}; {reason}"
        elif self.status is Status.SKIP:
            self.status, self.reason = Status.PASS, reason
        self.details |= details

    def failed(self, reason: str, **details: Any) -> None:
        """Record a failure (the first failure's reason is kept)."""
        if self.status is not Status.FAIL:
            self.status, self.reason = Status.FAIL, reason
        self.details |= details

    def as_json(self) -> dict[str, Any]:
        """The check in the JSON report."""
        return {
            "id": self.id,
            "title": self.title,
            "status": self.status.value,
            "reason": self.reason,
            "details": self.details,
        }


def in_force_hash(chunk: StoredChunk) -> str | None:
    """The document hash a chunk says judged it."""
    return None if chunk.in_force is None else chunk.in_force.get("document_hash")


#: The kit's GRF reference is its own estimate (the trial's 95th percentile), the device's a
#: calibration of its own: a sample counts as loaded above this share of the release level.
STANCE_MARGIN = 0.5


def judge_switches(
    check: Check, chunks: list[StoredChunk], *, served: Mapping[str, Mapping[str, Any]]
) -> None:
    """C7: each change of the set in force follows a sample the FSM could switch after.

    ``served``: the valid documents in the order the kit served them (hash → document).
    Observable on the wire: the chunk before a switch ends with a sample whose ``fsm_mode``
    is walk with θ below the old set's THR band and the foot loaded (GRF above the release
    level of the heel-strike detector, against the kit's estimate of the GRF reference), or
    sit with θ above the band — the necessary part of ``OnlineRecognizer.safe_to_switch`` —
    and the two chunks are consecutive in seq.
    """
    if not chunks:
        check.failed("the device sent no chunk while the trial recorded")
        return
    if any(c.in_force is None for c in chunks):
        check.failed("a chunk carries no thresholds_in_force: which set judged it is unknown")
        return
    if any(c.fsm_mode is None for c in chunks):
        check.failed("a chunk carries no fsm_mode column: the switch cannot be judged")
        return
    order = list(served)
    grf = np.concatenate([np.asarray(c.grf, dtype=np.float64) for c in chunks])
    reference = grf_reference_level(grf, DetectorConfig())
    switches = []
    for before, after in itertools.pairwise(chunks):
        old, new = in_force_hash(before), in_force_hash(after)
        if old == new:
            continue
        if old is None or new is None or old not in served or new not in served:
            check.failed(f"chunk {after.seq} changed to a set that is not a newer one served")
            return
        if order.index(new) < order.index(old):
            check.failed(f"chunk {after.seq} changed to a set that is not the newer one served")
            return
        switches.append(_judge_one(check, before, after, served[old], reference))
    check.details |= {"switches": switches, "grf_reference_estimate": reference}
    if not switches:
        check.failed("no switch was observed while recording: the new sets never came into force")
    elif len(switches) < len(order) - 1:
        check.failed(f"{len(switches)} switch(es) for {len(order) - 1} newer documents served")
    else:
        check.passed(f"{len(switches)} switches, each after a safe sample")


def _judge_one(
    check: Check,
    before: StoredChunk,
    after: StoredChunk,
    old: Mapping[str, Any],
    reference: float,
) -> dict[str, Any]:
    """One switch, between ``before`` (old set) and ``after`` (new set)."""
    assert before.fsm_mode is not None
    code, theta, grf = before.fsm_mode[-1], before.thigh_angle_deg[-1], before.grf[-1]
    low, high = old["thr_band_deg"]
    release = float(old["detector"].get("hs_release_fraction", 0.075)) * reference
    found = {
        "chunk_seq": after.seq,
        "last_sample_before": {"fsm_mode": _mode_name(code), "thigh_angle_deg": theta, "grf": grf},
        "thr_band_deg": [low, high],
    }
    # A pause in the samples between the two chunks (the source paused) is allowed: the last
    # sample the FSM saw must be a safe one all the same (section 3, also for an idle switch).
    gap_s = after.t0_s - (before.t0_s + before.n_samples / before.sample_rate_hz)
    found["pause_s"] = round(gap_s, 4)
    mode = Mode.from_code(code) if 0 <= code < len(MODES) else None
    if before.seq + 1 != after.seq:
        problem = f"chunks {before.seq} and {after.seq} are not consecutive"
    elif mode is Mode.WALK and theta >= low:
        problem = f"walk with θ {theta:.1f}° not below the band's {low:g}°"
    elif mode is Mode.WALK and grf <= STANCE_MARGIN * release:
        problem = (
            f"walk in swing (GRF {grf:.1f} ≤ {STANCE_MARGIN * release:.1f}, half the "
            "heel-strike release level)"
        )
    elif mode is Mode.SIT and theta <= high:
        problem = f"sit with θ {theta:.1f}° not above the band's {high:g}°"
    elif mode not in (Mode.WALK, Mode.SIT):
        problem = f"in {_mode_name(code)}"
    else:
        return found | {"safe": True}
    check.failed(f"switched at chunk {after.seq} after a sample {problem}: not a safe moment")
    return found | {"safe": False, "problem": problem}


def _mode_name(code: int) -> str:
    return Mode.from_code(code).value if 0 <= code < len(MODES) else f"code {code} (unlabelled)"


def judge_resends(check: Check, uploads: list[Upload], chunks: Mapping[int, StoredChunk]) -> None:
    """C8: every faulted chunk re-sent byte for byte, no conflict, no gap among the stored seqs."""
    faulted = [u for u in uploads if u.fault is not None]
    missing = {Fault.BUSY, Fault.DROP} - {u.fault for u in faulted}
    if missing:
        check.failed(
            f"the trial ended before the kit could inject {sorted(m.value for m in missing)}"
        )
    for fault_upload in faulted:
        seq = fault_upload.seq
        again = [u for u in uploads if u.seq == seq and u.at_s > fault_upload.at_s]
        if not again:
            check.failed(f"chunk {seq} was never re-sent after {fault_upload.fault}")
        elif any(u.status == 409 for u in again):
            check.failed(f"chunk {seq} was re-sent with other samples (409)")
        elif not all(u.identical for u in again):
            check.failed(f"chunk {seq} was re-sent with other bytes (or thresholds_in_force)")
    conflicts = sorted({u.seq for u in uploads if u.status == 409 and u.seq in chunks})
    if conflicts:
        check.failed(f"chunks {conflicts[:5]} were re-sent with other samples (409)")
    seqs = sorted(chunks)
    gaps = sorted(set(range(seqs[0], seqs[-1] + 1)) - set(seqs)) if seqs else []
    if gaps:
        check.failed(f"seqs missing among the stored chunks: {gaps[:10]}")
    resends = sum(1 for u in uploads if u.status == 200)
    check.passed(
        f"{len(faulted)} faulted chunk(s) re-sent byte for byte; seqs {seqs[0] if seqs else '-'}"
        f"..{seqs[-1] if seqs else '-'} stored once each, no gap",
        stored_chunks=len(seqs),
        resends_answered_200=resends,
        faults={str(u.seq): str(u.fault) for u in faulted},
    )


def judge_reports(
    check: Check,
    reports: list[Report],
    chunks: list[StoredChunk],
    valid: Mapping[str, Mapping[str, Any]],
) -> None:
    """C9: what the device reports applied is a served document; its chunks name that one."""
    applied = {
        (r.body.get("applied_version"), r.body.get("applied_document_hash")) for r in reports
    } - {(None, None)}
    for version, digest in sorted(applied, key=str):
        doc = valid.get(str(digest))
        if doc is None:
            check.failed(f"reported applied hash {digest} is no valid document the kit served")
        elif doc["version"] != version:
            check.failed(f"reported v{version} with the hash of v{doc['version']}")
    hashes = {digest for _, digest in applied}
    for chunk in chunks:
        digest = in_force_hash(chunk)
        doc = valid.get(str(digest))
        if digest not in hashes or doc is None:
            check.failed(f"chunk {chunk.seq} names {digest}, which the device never reported")
            return
        assert chunk.in_force is not None
        if chunk.in_force.get("threshold_set_id") != doc["threshold_set_id"]:
            check.failed(f"chunk {chunk.seq}'s threshold_set_id is not its document's")
            return
    if not chunks:
        check.failed("no chunk to compare the reports with")
        return
    last = reports[-1].body if reports else {}
    if last.get("applied_document_hash") != in_force_hash(chunks[-1]):
        check.failed("the last report's applied hash is not the one of the last chunk")
        return
    check.passed(
        f"{len(applied)} applied document(s) reported, each one the kit served; "
        f"{len(chunks)} chunks name them"
    )
