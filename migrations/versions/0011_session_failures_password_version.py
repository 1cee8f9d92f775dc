"""login_failures.auth_token_id, users.password_version and auth_tokens.password_version

A wrong password sent through a session (an approval's signature, the current password of a
password change) is now also counted per session (``login_failures.auth_token_id``): the
session ends when its own failures reach the limit, whatever addresses they came from
(review finding M1). A session or bearer token is valid only for the password it was issued
against (``auth_tokens.password_version`` equal to ``users.password_version``): a login that
verified the old password while the password was changed cannot keep a live token (review
finding M3). ``login_failures.pending``: a failure slot taken before its password is verified
(review finding H2). Existing rows: no session failures, version 0 everywhere (all valid).

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-26
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None

# Plain ALTER TABLE on both backends, as in 0009 (NOT NULL with a constant default is allowed
# on SQLite).


def upgrade() -> None:
    op.add_column("login_failures", sa.Column("auth_token_id", sa.Integer(), nullable=True))
    op.create_index("ix_login_failures_auth_token", "login_failures", ["auth_token_id"])
    op.add_column(
        "login_failures",
        sa.Column("pending", sa.Boolean(), server_default=sa.false(), nullable=False),
    )
    for table in ("users", "auth_tokens"):
        op.add_column(
            table,
            sa.Column(
                "password_version", sa.Integer(), server_default=sa.text("0"), nullable=False
            ),
        )


def downgrade() -> None:
    for table in ("auth_tokens", "users"):
        op.drop_column(table, "password_version")
    op.drop_column("login_failures", "pending")
    op.drop_index("ix_login_failures_auth_token", table_name="login_failures")
    op.drop_column("login_failures", "auth_token_id")
