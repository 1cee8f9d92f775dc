"""bo_observations.pair

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

# Plain ALTER TABLE on both backends, as in 0002 (no batch rebuild of the table).


def upgrade() -> None:
    op.add_column("bo_observations", sa.Column("pair", sa.String(length=16), nullable=True))
    # Every job before this revision tuned one pair: its observations are of that pair.
    op.execute(
        "UPDATE bo_observations SET pair = "
        "(SELECT tuning_jobs.pair FROM tuning_jobs WHERE tuning_jobs.id = bo_observations.job_id)"
    )


def downgrade() -> None:
    # Jobs of pair "all" keep their rows; a 0002 server cannot run or resume them.
    op.drop_column("bo_observations", "pair")
