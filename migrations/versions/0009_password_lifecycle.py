"""users.password_changed_at and users.must_change_password

Passwords can now be changed by their user, reset by an administrator (who sets a temporary
one that must be changed at the next login: ``must_change_password``) and, where
``EXOTUNE_PASSWORD_MAX_AGE_DAYS`` is set, expire (counted from ``password_changed_at``).
Existing accounts set their password when they were created, so their ``password_changed_at``
is their ``created_at``.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-25
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

# Plain ALTER TABLE on both backends, as in 0002 (batch mode would rebuild ``users`` on
# SQLite). SQLite adds a NOT NULL column only with a constant default, so
# password_changed_at stays nullable; every row gets a value here and from the server.


def upgrade() -> None:
    op.add_column("users", sa.Column("password_changed_at", sa.DateTime(timezone=True)))
    op.add_column(
        "users",
        sa.Column("must_change_password", sa.Boolean(), server_default=sa.false(), nullable=False),
    )
    op.execute(sa.text("UPDATE users SET password_changed_at = created_at"))


def downgrade() -> None:
    op.drop_column("users", "must_change_password")
    op.drop_column("users", "password_changed_at")
