"""Small helpers shared by the services."""

from __future__ import annotations

from typing import TypeVar

from sqlalchemy.orm import Session

from ..db.base import INT_MAX, Base
from ..errors import NotFoundError

RowT = TypeVar("RowT", bound=Base)


def get_or_404(session: Session, model: type[RowT], entity_id: int, noun: str) -> RowT:
    """The row of ``model`` with this id, or a 404 saying "There is no <noun> with id N"."""
    row = session.get(model, entity_id) if abs(entity_id) <= INT_MAX else None
    if row is None:
        raise NotFoundError(f"There is no {noun} with id {entity_id}.")
    return row
