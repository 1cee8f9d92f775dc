"""``/personalization-runs/{id}/scoreboard``: each set on each trial of a run, scored."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import CurrentUser, SessionDep
from ..schemas.scoreboard import ScoreboardOut
from ..services import scoreboard
from . import PathInt, documented

router = APIRouter(prefix="/personalization-runs", tags=["personalization runs"])


@router.get("/{run_id}/scoreboard", responses=documented(status_404="No such run."))
def get_scoreboard(run_id: PathInt, session: SessionDep, _user: CurrentUser) -> ScoreboardOut:
    """The run's scoreboard; rows missing or stale (labels, samples, candidate) are scored first."""
    return ScoreboardOut.model_validate(scoreboard.scoreboard(session, run_id=run_id))
