"""tuning_jobs.label_fingerprints: what the labels of each trial a job used were

A job was stale ("labels of the trials this job used have changed") whenever a trial's label
revision moved, even after the labels were moved back to where the job read them (issue 20).
The job now also keeps a fingerprint of each trial's labels as it read them (the active labels'
corrected times and modes); staleness compares those. Jobs that ran before have none (null):
their staleness stays by revision.

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-24
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0014"
down_revision = "0013"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("tuning_jobs") as batch:
        batch.add_column(sa.Column("label_fingerprints", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("tuning_jobs") as batch:
        batch.drop_column("label_fingerprints")
