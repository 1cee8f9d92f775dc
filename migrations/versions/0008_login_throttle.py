"""Login throttle by (email, address) pair, account and address; refused logins counted

Issue 17, finding 8: five wrong logins from anywhere locked an account, and every refused
attempt was a hash-chained audit entry. The throttle now counts failures per (email,
client) pair, per client and per account (the indexes below find the newest of each), a
successful login ends the failure run of its own pair only (``auth_tokens.client``, None
for the logins before), and the refusals of one block are counted in ``login_refusals``
(outside the chain) instead of one audit entry each (services/login_throttle.py).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-26
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

OPEN = sa.text("reported_at IS NULL")


def upgrade() -> None:
    op.add_column("auth_tokens", sa.Column("client", sa.String(length=64), nullable=True))
    op.drop_index("ix_login_failures_email", table_name="login_failures")
    op.create_index("ix_login_failures_email_at", "login_failures", ["email", "at"])
    op.create_index("ix_login_failures_pair", "login_failures", ["email", "client", "at"])
    op.create_index("ix_login_failures_client_at", "login_failures", ["client", "at"])
    op.create_table(
        "login_refusals",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("scope", sa.String(length=8), nullable=False),
        sa.Column("email", sa.String(length=320), nullable=False),
        sa.Column("client", sa.String(length=64), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("until", sa.DateTime(timezone=True), nullable=False),
        sa.Column("blocked_entry_id", sa.Integer(), nullable=True),
        sa.Column("refused", sa.Integer(), nullable=False),
        sa.Column("first_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("last_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("reported_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "scope IN ('pair', 'client', 'account')", name=op.f("ck_login_refusals_scope")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_login_refusals")),
    )
    op.create_index(
        "uq_login_refusals_open",
        "login_refusals",
        ["scope", "email", "client"],
        unique=True,
        sqlite_where=OPEN,
        postgresql_where=OPEN,
    )
    op.create_index(
        "ix_login_refusals_open_until",
        "login_refusals",
        ["until"],
        sqlite_where=OPEN,
        postgresql_where=OPEN,
    )


def downgrade() -> None:
    # The refusal counts not yet carried into the audit log are lost with the table.
    op.drop_index("ix_login_refusals_open_until", table_name="login_refusals")
    op.drop_index("uq_login_refusals_open", table_name="login_refusals")
    op.drop_table("login_refusals")
    op.drop_index("ix_login_failures_client_at", table_name="login_failures")
    op.drop_index("ix_login_failures_pair", table_name="login_failures")
    op.drop_index("ix_login_failures_email_at", table_name="login_failures")
    op.create_index("ix_login_failures_email", "login_failures", ["email"])
    with op.batch_alter_table("auth_tokens") as batch:
        batch.drop_column("client")
