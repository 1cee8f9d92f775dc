"""The messages of the live trial socket (``/trials/{id}/live``), built from stored data.

The route and the hub only carry them; docs/api.md lists their fields.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np

from ...core.types import MODES
from ..serialization import finite_list
from .chunks import ChunkData

Message = dict[str, Any]
LabelAction = Literal["created", "updated", "deleted"]


def hello(trial: Message) -> Message:
    """The first message: the trial (``TrialOut`` JSON) and the server clock."""
    return {"type": "hello", "trial": trial, "server_time_s": time.time()}


def ping() -> Message:
    """The keep-alive message, with the server clock."""
    return {"type": "ping", "server_time_s": time.time()}


def chunk(*, trial_id: int, seq: int, data: ChunkData) -> Message:
    """A newly stored chunk: its samples (float32 values as stored) and FSM modes."""
    codes = data.columns.get("fsm_mode")
    modes = None
    if codes is not None:
        modes = [None if c < 0 else MODES[c].value for c in codes.astype(np.int64).tolist()]
    return {
        "type": "chunk",
        "trial_id": trial_id,
        "seq": seq,
        "t0_s": data.t0_s,
        "sample_rate_hz": data.sample_rate_hz,
        "n_samples": data.n_samples,
        "thigh_angle_deg": finite_list(data.columns["thigh_angle_deg"]),
        "grf": finite_list(data.columns["grf"]),
        "fsm_mode": modes,
    }


def label(action: LabelAction, label_json: Message) -> Message:
    """A label was created, updated or deleted (``LabelOut`` JSON)."""
    return {"type": "label", "action": action, "label": label_json}


def trial(trial_json: Message) -> Message:
    """The trial changed (it stopped): ``TrialOut`` JSON."""
    return {"type": "trial", "trial": trial_json}


def shadow(
    *,
    trial_id: int,
    seq: int,
    t0_s: float,
    sample_rate_hz: float,
    set_id: int,
    step: int | None,
    fsm_mode: list[str],
) -> Message:
    """A stored chunk replayed through the run's candidate: its mode per sample."""
    return {
        "type": "shadow",
        "trial_id": trial_id,
        "seq": seq,
        "t0_s": t0_s,
        "sample_rate_hz": sample_rate_hz,
        "n_samples": len(fsm_mode),
        "set_id": set_id,
        "step": step,
        "fsm_mode": fsm_mode,
    }


def scoreboard(run_id: int) -> Message:
    """The run's scoreboard changed: fetch it again."""
    return {"type": "scoreboard", "run_id": run_id}
