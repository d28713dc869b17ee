"""Navigation diagnostics of a result: reach, closest approach and the per-step goal trace (nullable: rows stored
before this revision read as unknown).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-20
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0002'
down_revision: str | None = '0001'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('results', schema=None) as batch_op:
        batch_op.add_column(sa.Column('reach', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('min_euclidean_to_goal', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('goal_trace', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('results', schema=None) as batch_op:
        batch_op.drop_column('goal_trace')
        batch_op.drop_column('min_euclidean_to_goal')
        batch_op.drop_column('reach')
