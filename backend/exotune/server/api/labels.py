"""``/labels/{id}``: edit or delete one label, or read its edit history."""

from __future__ import annotations

from fastapi import APIRouter, BackgroundTasks, Response, status

from ..deps import CurrentUser, SessionDep
from ..schemas.labels import LabelEditOut, LabelOut, LabelUpdate
from ..services import labels, live, scoreboard
from ..services.audit import actor_of
from . import MAX_PAGE, PageLimit, PageOffset, PathInt, documented
from .live import LiveHubDep

router = APIRouter(prefix="/labels", tags=["labels"])

_404 = documented(status_404="No such label.")


@router.patch("/{label_id}", responses=_404 | documented(status_409="The label was deleted."))
def update_label(
    label_id: PathInt,
    body: LabelUpdate,
    background: BackgroundTasks,
    session: SessionDep,
    user: CurrentUser,
    live_hub: LiveHubDep,
) -> LabelOut:
    """Change the fields sent of a label; the corrected time is recomputed."""
    label = labels.update_label(
        session, label_id=label_id, changes=body, user_id=user.id, actor=actor_of(user=user)
    )
    out = LabelOut.model_validate(label)
    message = live.label("updated", out.model_dump(mode="json"))
    background.add_task(live_hub.publish, out.trial_id, message)  # after the commit
    for target, notice in scoreboard.notices(session, trial_id=out.trial_id):
        background.add_task(live_hub.publish, target, notice)
    return out


@router.delete("/{label_id}", status_code=status.HTTP_204_NO_CONTENT, responses=_404)
def delete_label(
    label_id: int,
    background: BackgroundTasks,
    session: SessionDep,
    user: CurrentUser,
    live_hub: LiveHubDep,
) -> Response:
    """Delete a label (soft: it stays in the history)."""
    labels.delete_label(session, label_id=label_id, user_id=user.id, actor=actor_of(user=user))
    out = LabelOut.model_validate(labels.get_label(session, label_id=label_id))
    message = live.label("deleted", out.model_dump(mode="json"))
    background.add_task(live_hub.publish, out.trial_id, message)  # after the commit
    for target, notice in scoreboard.notices(session, trial_id=out.trial_id):
        background.add_task(live_hub.publish, target, notice)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{label_id}/history", responses=_404)
def label_history(
    label_id: int,
    session: SessionDep,
    _user: CurrentUser,
    limit: PageLimit = MAX_PAGE,
    offset: PageOffset = 0,
) -> list[LabelEditOut]:
    """List a label's edits oldest first: its creation, changes and deletion."""
    edits = labels.label_history(session, label_id=label_id, limit=limit, offset=offset)
    return [LabelEditOut.model_validate(x) for x in edits]
