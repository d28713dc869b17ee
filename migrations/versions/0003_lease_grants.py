"""Lease grants: every lease the scheduler granted, with its episode and sim worker, kept after the lease ends so
that a result is accepted only for a lease that was granted for its episode and from the worker it went to.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0003'
down_revision: str | None = '0002'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('lease_grants',
    sa.Column('lease_id', sa.String(length=64), nullable=False),
    sa.Column('task_id', sa.Integer(), nullable=False),
    sa.Column('sim_worker', sa.String(length=256), nullable=False),
    sa.Column('granted_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['task_id'], ['episode_tasks.id'], name=op.f('fk_lease_grants_task_id_episode_tasks'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('lease_id', name=op.f('pk_lease_grants'))
    )
    with op.batch_alter_table('lease_grants', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_lease_grants_task_id'), ['task_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('lease_grants', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_lease_grants_task_id'))
    op.drop_table('lease_grants')
