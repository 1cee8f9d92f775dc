"""Exploration trials: a proposed set signed for one trial only; what was in force per chunk

Issue 19, item 4: a clinician may sign a candidate for a session's next trial only
(``exploration_grants``, with the set approved when it was signed and the time by which it
must bind to a trial); the device reports per chunk which set was in force
(``sample_chunks.thresholds_in_force``, nullable: older chunks and imports have none).

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-24
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0013"
down_revision = "0012"
branch_labels = None
depends_on = None

PENDING = sa.text("status = 'pending'")


def upgrade() -> None:
    with op.batch_alter_table("sample_chunks") as batch:
        batch.add_column(sa.Column("thresholds_in_force", sa.JSON(), nullable=True))
    op.create_table(
        "exploration_grants",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("threshold_set_id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("trial_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("max_duration_s", sa.Integer(), nullable=False),
        sa.Column("granted_by", sa.Integer(), nullable=True),
        sa.Column("granted_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("approved_set_id", sa.Integer(), nullable=True),
        sa.Column("bind_before", sa.DateTime(timezone=True), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("end_reason", sa.String(length=255), nullable=True),
        sa.Column("document", sa.JSON(), nullable=True),
        sa.CheckConstraint(
            "status IN ('pending', 'in_force', 'done', 'revoked', 'expired')",
            name=op.f("ck_exploration_grants_status"),
        ),
        sa.CheckConstraint(
            "max_duration_s BETWEEN 10 AND 900", name=op.f("ck_exploration_grants_max_duration_s")
        ),
        sa.ForeignKeyConstraint(
            ["threshold_set_id"],
            ["threshold_sets.id"],
            name=op.f("fk_exploration_grants_threshold_set_id_threshold_sets"),
        ),
        sa.ForeignKeyConstraint(
            ["approved_set_id"],
            ["threshold_sets.id"],
            name=op.f("fk_exploration_grants_approved_set_id_threshold_sets"),
        ),
        sa.ForeignKeyConstraint(
            ["session_id"], ["sessions.id"], name=op.f("fk_exploration_grants_session_id_sessions")
        ),
        sa.ForeignKeyConstraint(
            ["trial_id"], ["trials.id"], name=op.f("fk_exploration_grants_trial_id_trials")
        ),
        sa.ForeignKeyConstraint(
            ["granted_by"], ["users.id"], name=op.f("fk_exploration_grants_granted_by_users")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_exploration_grants")),
        sa.UniqueConstraint("trial_id", name="uq_exploration_grants_trial"),
    )
    op.create_index(
        op.f("ix_exploration_grants_threshold_set_id"), "exploration_grants", ["threshold_set_id"]
    )
    op.create_index(op.f("ix_exploration_grants_session_id"), "exploration_grants", ["session_id"])
    op.create_index(
        "uq_exploration_grants_one_pending",
        "exploration_grants",
        ["session_id"],
        unique=True,
        sqlite_where=PENDING,
        postgresql_where=PENDING,
    )


def downgrade() -> None:
    op.drop_index("uq_exploration_grants_one_pending", table_name="exploration_grants")
    op.drop_table("exploration_grants")
    with op.batch_alter_table("sample_chunks") as batch:
        batch.drop_column("thresholds_in_force")
