"""A trial's samples: concatenated from its chunks in seq order; the core Trial built from them."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.orm import Session

from ...core.trial import Trial
from ...core.types import MODE_CODES, UNLABELLED, Mode
from ..db.models import LabelRow, SampleChunkRow, TrialRow
from ..serialization import finite_list
from .chunks import OPTIONAL, decode_chunk

FloatArray = npt.NDArray[np.float64]

# A label pressed within this much after a sample's time still applies to that sample:
# times are rebuilt from t0 + i / rate in float64 and can miss the label by rounding.
LABEL_TIME_TOLERANCE_S = 1e-6


def load_samples(session: Session, *, trial: TrialRow) -> dict[str, FloatArray]:
    """All samples of a trial in seq order; an optional column absent in a chunk is NaN there."""
    rows = list(
        session.scalars(
            select(SampleChunkRow)
            .where(SampleChunkRow.trial_id == trial.id)
            .order_by(SampleChunkRow.seq)
        )
    )
    decoded = [decode_chunk(row) for row in rows]
    present = {name for chunk in decoded for name in chunk}
    out: dict[str, FloatArray] = {}
    for name in ("time_s", "thigh_angle_deg", "grf", *OPTIONAL):
        if name not in present:
            continue
        parts = [
            np.asarray(chunk[name], dtype=np.float64)
            if name in chunk
            else np.full(len(chunk["time_s"]), np.nan)
            for chunk in decoded
        ]
        out[name] = np.concatenate(parts) if parts else np.zeros(0)
    if not decoded:
        out |= {"time_s": np.zeros(0), "thigh_angle_deg": np.zeros(0), "grf": np.zeros(0)}
    return out


def _mode_names(codes: FloatArray) -> list[Mode | None]:
    modes = list(MODE_CODES)
    return [None if not np.isfinite(c) or c < 0 else modes[int(c)] for c in codes]


def decimation_step(n_samples: int, max_points: int | None) -> int:
    """The stride that keeps at most ``max_points`` of ``n_samples``; 1 (all) without a limit."""
    return max(1, -(-n_samples // max_points)) if max_points else 1


def samples_document(
    session: Session, *, trial: TrialRow, max_points: int | None = None
) -> dict[str, Any]:
    """The samples of a trial as JSON arrays, decimated to at most ``max_points`` by striding."""
    samples = load_samples(session, trial=trial)
    n = len(samples["time_s"])
    step = decimation_step(n, max_points)
    doc: dict[str, Any] = {
        "trial_id": trial.id,
        "sample_rate_hz": trial.sample_rate_hz,
        "n_samples": n,
        "step": step,
    }
    for name in ("time_s", "thigh_angle_deg", "grf", "thigh_velocity_deg_s"):
        if name in samples:
            doc[name] = finite_list(samples[name][::step])
    if "fsm_mode" in samples:
        doc["fsm_mode"] = _mode_names(samples["fsm_mode"][::step])
    return doc


def active_labels(session: Session, *, trial_id: int) -> list[LabelRow]:
    """The labels of a trial that are not deleted, by corrected time."""
    return list(
        session.scalars(
            select(LabelRow)
            .where(LabelRow.trial_id == trial_id, LabelRow.deleted_at.is_(None))
            .order_by(LabelRow.t_s, LabelRow.id)
        )
    )


def mode_per_sample(time_s: FloatArray, labels: list[LabelRow]) -> npt.NDArray[np.int8]:
    """Mode codes from label intervals: each label holds until the next; before the first, -1."""
    times = np.array([label.t_s for label in labels], dtype=np.float64)
    codes = np.array([Mode(label.mode).code for label in labels] + [UNLABELLED], dtype=np.int8)
    index = np.searchsorted(times, time_s + LABEL_TIME_TOLERANCE_S, side="right") - 1
    return codes[index]  # index -1 picks the trailing UNLABELLED


def core_trial(
    samples: dict[str, FloatArray], labels: list[LabelRow], *, metadata: dict[str, str], name: str
) -> Trial:
    """The core Trial of stored samples and labels (device velocity only when complete)."""
    velocity = samples.get("thigh_velocity_deg_s")
    if velocity is not None and not np.isfinite(velocity).all():
        velocity = None
    return Trial(
        time_s=samples["time_s"],
        thigh_angle_deg=samples["thigh_angle_deg"],
        grf=samples["grf"],
        mode=mode_per_sample(samples["time_s"], labels),
        thigh_velocity_deg_s=velocity,
        metadata=metadata,
        name=name,
    )
