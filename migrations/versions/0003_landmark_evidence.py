"""landmark_evidence: camera crops of each landmark's best observations (JPEG), deleted with the landmark

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-28
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "landmark_evidence",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("landmark_id", sa.Integer(), nullable=False),
        sa.Column("stamp_ns", sa.BigInteger(), nullable=False),
        sa.Column("robot_id", sa.String(length=64), nullable=False),
        sa.Column("score", sa.Float(), nullable=False),
        sa.Column("weight", sa.Float(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("jpeg", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["landmark_id"],
            ["landmarks.id"],
            name=op.f("fk_landmark_evidence_landmark_id_landmarks"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_landmark_evidence")),
        sqlite_autoincrement=True,
    )
    with op.batch_alter_table("landmark_evidence", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_landmark_evidence_landmark_id_weight"), ["landmark_id", "weight"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("landmark_evidence", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_landmark_evidence_landmark_id_weight"))
    op.drop_table("landmark_evidence")
