"""landmarks.drawn: the landmark's box is the one an operator drew (added or reshaped), not a fit to its points

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("landmarks") as batch:
        batch.add_column(sa.Column("drawn", sa.Boolean(), nullable=False, server_default=sa.false()))


def downgrade() -> None:
    with op.batch_alter_table("landmarks") as batch:
        batch.drop_column("drawn")
