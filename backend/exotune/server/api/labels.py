"""``/labels/{id}``: edit or delete one label, or read its edit history."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from ..deps import CurrentUser, SessionDep
from ..schemas.labels import LabelEditOut, LabelOut, LabelUpdate
from ..services import labels
from ..services.audit import actor_of
from . import documented

router = APIRouter(prefix="/labels", tags=["labels"])

_404 = documented(status_404="No such label.")


@router.patch("/{label_id}", responses=_404 | documented(status_409="The label was deleted."))
def update_label(
    label_id: int, body: LabelUpdate, session: SessionDep, user: CurrentUser
) -> LabelOut:
    """Change the fields sent of a label; the corrected time is recomputed."""
    label = labels.update_label(
        session, label_id=label_id, changes=body, user_id=user.id, actor=actor_of(user=user)
    )
    return LabelOut.model_validate(label)


@router.delete("/{label_id}", status_code=status.HTTP_204_NO_CONTENT, responses=_404)
def delete_label(label_id: int, session: SessionDep, user: CurrentUser) -> Response:
    """Delete a label (soft: it stays in the history)."""
    labels.delete_label(session, label_id=label_id, user_id=user.id, actor=actor_of(user=user))
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{label_id}/history", responses=_404)
def label_history(label_id: int, session: SessionDep, _user: CurrentUser) -> list[LabelEditOut]:
    """List a label's edits oldest first: its creation, changes and deletion."""
    edits = labels.label_history(session, label_id=label_id)
    return [LabelEditOut.model_validate(x) for x in edits]
