"""service_state: facts that outlive the rows they are about (an API key has existed on this database)

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "service_state",
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("value", sa.Text(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_service_state")),
    )
    # A database that holds a key row (active or revoked) has had keys. One statement, so that
    # offline (--sql) migrations write it too.
    op.execute(
        "INSERT INTO service_state (name, value, updated_at) "
        "SELECT 'keys_existed', '1', CURRENT_TIMESTAMP WHERE EXISTS (SELECT 1 FROM api_keys)"
    )


def downgrade() -> None:
    op.drop_table("service_state")
