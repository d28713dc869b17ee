"""Episode replay data: the job option keep_frames, the landmark nodes of a result, and the first-person frames kept
with it (JPEG, NULL when the job's frame cap dropped it). Rows stored before read as 0 frames and no landmarks.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0004'
down_revision: str | None = '0003'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('keep_frames', sa.Integer(), nullable=False, server_default='0'))
    with op.batch_alter_table('results', schema=None) as batch_op:
        batch_op.add_column(sa.Column('landmarks', sa.JSON(), nullable=True))
    op.create_table('episode_frames',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('job_id', sa.Integer(), nullable=False),
    sa.Column('task_id', sa.Integer(), nullable=False),
    sa.Column('position', sa.Integer(), nullable=False),
    sa.Column('step', sa.Integer(), nullable=False),
    sa.Column('width', sa.Integer(), nullable=False),
    sa.Column('height', sa.Integer(), nullable=False),
    sa.Column('waypoint', sa.JSON(), nullable=True),
    sa.Column('jpeg', sa.LargeBinary(), nullable=True),
    sa.Column('n_bytes', sa.Integer(), nullable=False),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_episode_frames_job_id_jobs'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['task_id'], ['episode_tasks.id'], name=op.f('fk_episode_frames_task_id_episode_tasks'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_episode_frames')),
    sa.UniqueConstraint('task_id', 'position', name=op.f('uq_episode_frames_task_id_position'))
    )
    with op.batch_alter_table('episode_frames', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_episode_frames_job_id'), ['job_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('episode_frames', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_episode_frames_job_id'))
    op.drop_table('episode_frames')
    with op.batch_alter_table('results', schema=None) as batch_op:
        batch_op.drop_column('landmarks')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_column('keep_frames')
