"""subjects.code_changed_at: when the subject's code last changed

A device orders threshold documents per subject code (docs/device-channel.md, section 1,
rule 5): a document naming another code must be issued after the one it replaces. Renaming
a subject during an open session re-issued its set under the new code with the same
``issued_at`` (the approval or the session start), so the device refused it as a replay
(issue 17, review finding F6). The twin now issues a document no earlier than the code's
last change. Existing subjects have no recorded change (null): their documents keep their
``issued_at``.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-24
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("subjects") as batch:
        batch.add_column(sa.Column("code_changed_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("subjects") as batch:
        batch.drop_column("code_changed_at")
