"""Personalization runs during a session, their steps, shadow scores; trials.labels_done_at

Issue 19: a clinician starts a run on a session; each trial whose labels are complete
(``trials.labels_done_at``, or stopped and quiet for the run's ``quiet_s``) queues a step, a
tuning job over the subject's labelled trials so far; the newest step's proposed set is
replayed in shadow on every new trial and scored against the labels beside the approved set
(``shadow_scores``, one row per run × trial × set). At most one active run per session.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-24
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0012"
down_revision = "0011"
branch_labels = None
depends_on = None

ACTIVE = sa.text("status = 'active'")


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("labels_done_at", sa.DateTime(timezone=True), nullable=True))
    op.create_table(
        "personalization_runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("subject_id", sa.Integer(), nullable=False),
        sa.Column("method", sa.String(length=8), nullable=False),
        sa.Column("pairs", sa.JSON(), nullable=False),
        sa.Column("budget_per_pair", sa.Integer(), nullable=False),
        sa.Column("step_iterations", sa.Integer(), nullable=False),
        sa.Column("quiet_s", sa.Float(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("end_reason", sa.String(length=16), nullable=True),
        sa.Column("candidate_set_id", sa.Integer(), nullable=True),
        sa.Column("created_by", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_by", sa.Integer(), nullable=True),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "status IN ('active', 'ended')", name=op.f("ck_personalization_runs_status")
        ),
        sa.CheckConstraint(
            "end_reason IS NULL OR end_reason IN "
            "('approved', 'stopped', 'budget', 'session_ended')",
            name=op.f("ck_personalization_runs_end_reason"),
        ),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["sessions.id"],
            name=op.f("fk_personalization_runs_session_id_sessions"),
        ),
        sa.ForeignKeyConstraint(
            ["subject_id"],
            ["subjects.id"],
            name=op.f("fk_personalization_runs_subject_id_subjects"),
        ),
        sa.ForeignKeyConstraint(
            ["candidate_set_id"],
            ["threshold_sets.id"],
            name=op.f("fk_personalization_runs_candidate_set_id_threshold_sets"),
        ),
        sa.ForeignKeyConstraint(
            ["created_by"], ["users.id"], name=op.f("fk_personalization_runs_created_by_users")
        ),
        sa.ForeignKeyConstraint(
            ["ended_by"], ["users.id"], name=op.f("fk_personalization_runs_ended_by_users")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_personalization_runs")),
    )
    op.create_index(
        op.f("ix_personalization_runs_session_id"), "personalization_runs", ["session_id"]
    )
    op.create_index(
        op.f("ix_personalization_runs_subject_id"), "personalization_runs", ["subject_id"]
    )
    op.create_index(
        "uq_personalization_runs_one_active",
        "personalization_runs",
        ["session_id"],
        unique=True,
        sqlite_where=ACTIVE,
        postgresql_where=ACTIVE,
    )
    op.create_table(
        "personalization_steps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("trial_ids", sa.JSON(), nullable=False),
        sa.Column("label_revisions", sa.JSON(), nullable=False),
        sa.Column("threshold_set_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id"],
            ["personalization_runs.id"],
            name=op.f("fk_personalization_steps_run_id_personalization_runs"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["job_id"], ["tuning_jobs.id"], name=op.f("fk_personalization_steps_job_id_tuning_jobs")
        ),
        sa.ForeignKeyConstraint(
            ["threshold_set_id"],
            ["threshold_sets.id"],
            name=op.f("fk_personalization_steps_threshold_set_id_threshold_sets"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_personalization_steps")),
        sa.UniqueConstraint("run_id", "number", name="uq_personalization_steps_number"),
    )
    op.create_index(op.f("ix_personalization_steps_run_id"), "personalization_steps", ["run_id"])
    op.create_index(op.f("ix_personalization_steps_job_id"), "personalization_steps", ["job_id"])
    op.create_table(
        "shadow_scores",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("trial_id", sa.Integer(), nullable=False),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("set_key", sa.String(length=32), nullable=False),
        sa.Column("threshold_set_id", sa.Integer(), nullable=True),
        sa.Column("trained_on", sa.Boolean(), nullable=False),
        sa.Column("scores", sa.JSON(), nullable=False),
        sa.Column("label_revision", sa.Integer(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("role IN ('approved', 'candidate')", name=op.f("ck_shadow_scores_role")),
        sa.ForeignKeyConstraint(
            ["run_id"],
            ["personalization_runs.id"],
            name=op.f("fk_shadow_scores_run_id_personalization_runs"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["trial_id"],
            ["trials.id"],
            name=op.f("fk_shadow_scores_trial_id_trials"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["threshold_set_id"],
            ["threshold_sets.id"],
            name=op.f("fk_shadow_scores_threshold_set_id_threshold_sets"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_shadow_scores")),
        sa.UniqueConstraint("run_id", "trial_id", "set_key", name="uq_shadow_scores_run_trial_set"),
    )
    op.create_index(op.f("ix_shadow_scores_run_id"), "shadow_scores", ["run_id"])
    op.create_index(op.f("ix_shadow_scores_trial_id"), "shadow_scores", ["trial_id"])


def downgrade() -> None:
    op.drop_table("shadow_scores")
    op.drop_table("personalization_steps")
    op.drop_index("uq_personalization_runs_one_active", table_name="personalization_runs")
    op.drop_table("personalization_runs")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("labels_done_at")
