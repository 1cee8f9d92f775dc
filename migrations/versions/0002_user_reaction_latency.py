"""users.reaction_latency_s

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

# Plain ALTER TABLE on both backends (SQLite >= 3.35 drops a column natively). Batch mode
# would rebuild ``users`` on SQLite, and dropping the old table with foreign keys on
# would cascade into auth_tokens or fail on the rows that reference users.


def upgrade() -> None:
    op.add_column(
        "users",
        sa.Column("reaction_latency_s", sa.Float(), server_default=sa.text("0.25"), nullable=False),
    )


def downgrade() -> None:
    op.drop_column("users", "reaction_latency_s")
