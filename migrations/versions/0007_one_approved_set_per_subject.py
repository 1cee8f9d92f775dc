"""threshold_sets: at most one approved set per subject (a unique partial index)

Concurrent approvals could leave two approved sets of one subject (issue 17, finding 1).
The service now approves in one conditional update under a write lock; this index makes
the database refuse a second approved set whatever gets past it.

A database written before may hold such pairs already. Approval supersedes the previously
approved set, so of each subject's approved sets the newest version stays approved and the
older ones become ``superseded`` (what the approval that raced would have done); the
migration prints each set it changes. The audit log keeps both approvals as they happened.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-24
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

APPROVED = sa.text("status = 'approved'")


def upgrade() -> None:
    connection = op.get_bind()
    doubled = connection.execute(
        sa.text(
            "SELECT older.id, older.subject_id, older.version FROM threshold_sets AS older "
            "JOIN threshold_sets AS newer ON newer.subject_id = older.subject_id "
            "AND newer.status = 'approved' AND newer.version > older.version "
            "WHERE older.status = 'approved'"
        )
    ).all()
    for set_id, subject_id, version in doubled:
        print(  # noqa: T201 - the operator must see what the migration changed
            f"0007: threshold set {set_id} (subject {subject_id}, version {version}) was approved "
            "beside a newer approved version; it is superseded now"
        )
        connection.execute(
            sa.text("UPDATE threshold_sets SET status = 'superseded' WHERE id = :id"),
            {"id": set_id},
        )
    op.create_index(
        "uq_threshold_sets_one_approved",
        "threshold_sets",
        ["subject_id"],
        unique=True,
        sqlite_where=APPROVED,
        postgresql_where=APPROVED,
    )


def downgrade() -> None:
    op.drop_index("uq_threshold_sets_one_approved", table_name="threshold_sets")
