"""Imported trials keep no uploaded file name (it may hold a person's name)

Before this revision an imported trial's ``name`` was its uploaded file's name
(``Mueller_Hans_walk1.csv``). exotune keeps pseudonymous data only: the names are cleared.
The audit log is hash-chained and is not rewritten: ``trial.imported`` entries written before
this revision still hold the file name under ``file`` (docs/import.md).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""

from __future__ import annotations

from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.execute("UPDATE trials SET name = NULL WHERE status = 'imported'")


def downgrade() -> None:
    pass  # the names are gone for good, which is the point
