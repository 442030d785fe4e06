"""The first schema: experiments and user scenarios.

Revision ID: 0001
Revises:
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

import server.store

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    utc = server.store.UTCDateTime()
    op.create_table(
        "experiments",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("owner", sa.String(512), nullable=False),
        sa.Column("scenario_id", sa.String(128), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("mode", sa.String(16), nullable=False),
        sa.Column("device", sa.String(16), nullable=False),
        sa.Column("rate_hz", sa.Float(), nullable=False),
        sa.Column("duration_s", sa.Float(), nullable=True),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("progress", sa.Float(), nullable=False),
        sa.Column("created_at", utc, nullable=False),
        sa.Column("started_at", utc, nullable=True),
        sa.Column("ended_at", utc, nullable=True),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("gains", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("loop", sa.JSON(), nullable=False),
        sa.Column("faults", sa.JSON(), nullable=False),
        sa.Column("recording", sa.Text(), nullable=True),
        sa.Column("recording_bytes", sa.Integer(), nullable=False),
        sa.Column("recording_error", sa.Text(), nullable=True),
    )
    op.create_index("ix_experiments_owner", "experiments", ["owner"])
    op.create_index("ix_experiments_scenario_id", "experiments", ["scenario_id"])
    op.create_index("ix_experiments_status", "experiments", ["status"])
    op.create_index("ix_experiments_created_at", "experiments", ["created_at"])
    op.create_table(
        "scenarios",
        sa.Column("id", sa.String(128), primary_key=True),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("body", sa.JSON(), nullable=False),
        sa.Column("created_at", utc, nullable=False),
    )


def downgrade() -> None:
    op.drop_table("scenarios")
    op.drop_index("ix_experiments_created_at", "experiments")
    op.drop_index("ix_experiments_status", "experiments")
    op.drop_index("ix_experiments_scenario_id", "experiments")
    op.drop_index("ix_experiments_owner", "experiments")
    op.drop_table("experiments")
