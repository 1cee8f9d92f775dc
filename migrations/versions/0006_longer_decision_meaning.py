"""threshold_sets.decision_meaning: text, not 255 characters

An approval despite the tuning job's verdict (issue 16) records, after the clinician's own
meaning (at most 255 characters), every regression it is approved despite; with several
transitions, false switches and wrong-mode time that exceeds 255 characters.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # PostgreSQL: a plain ALTER COLUMN; SQLite (which cannot alter a column's type) rebuilds
    # the table in batch mode (nothing references threshold_sets, so the copy is safe).
    with op.batch_alter_table("threshold_sets") as batch:
        batch.alter_column("decision_meaning", existing_type=sa.String(length=255), type_=sa.Text())


def downgrade() -> None:
    # A longer meaning is cut to 255 characters; the audit log keeps it whole.
    op.execute(
        "UPDATE threshold_sets SET decision_meaning = SUBSTR(decision_meaning, 1, 255) "
        "WHERE LENGTH(decision_meaning) > 255"
    )
    with op.batch_alter_table("threshold_sets") as batch:
        batch.alter_column("decision_meaning", existing_type=sa.Text(), type_=sa.String(length=255))
