"""Indexes for hot queries: tuning jobs by status, audit entries by entity

Chunks and labels by trial are indexed since 0001 (their (trial_id, …) unique constraints and
ix_sample_chunks_trial_id / ix_labels_trial_id).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

from __future__ import annotations

from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_tuning_jobs_status", "tuning_jobs", ["status"])
    op.create_index("ix_audit_events_entity", "audit_events", ["entity_type", "entity_id"])


def downgrade() -> None:
    op.drop_index("ix_audit_events_entity", table_name="audit_events")
    op.drop_index("ix_tuning_jobs_status", table_name="tuning_jobs")
