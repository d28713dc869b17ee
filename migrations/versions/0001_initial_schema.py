"""Initial schema: jobs, episode tasks (leases), results, workers, interventions.

Revision ID: 0001
Revises: (none)
Create Date: 2026-12-14
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0001'
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('jobs',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('state', sa.String(length=16), nullable=False),
    sa.Column('agent', sa.String(length=64), nullable=False),
    sa.Column('variant', sa.JSON(), nullable=False),
    sa.Column('checkpoint', sa.String(length=1024), nullable=True),
    sa.Column('split', sa.String(length=128), nullable=False),
    sa.Column('subset', sa.String(length=128), nullable=True),
    sa.Column('filters', sa.JSON(), nullable=False),
    sa.Column('max_episodes', sa.Integer(), nullable=True),
    sa.Column('hf_mode', sa.String(length=16), nullable=False),
    sa.Column('seed', sa.Integer(), nullable=False),
    sa.Column('priority', sa.Integer(), nullable=False),
    sa.Column('total_episodes', sa.Integer(), nullable=False),
    sa.Column('last_served_seq', sa.Integer(), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_jobs'))
    )
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_jobs_state'), ['state'], unique=False)

    op.create_table('workers',
    sa.Column('id', sa.String(length=256), nullable=False),
    sa.Column('kind', sa.String(length=16), nullable=False),
    sa.Column('host', sa.String(length=256), nullable=True),
    sa.Column('first_seen', sa.DateTime(timezone=True), nullable=False),
    sa.Column('last_seen', sa.DateTime(timezone=True), nullable=False),
    sa.Column('alive', sa.Boolean(), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_workers'))
    )
    op.create_table('episode_tasks',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('job_id', sa.Integer(), nullable=False),
    sa.Column('position', sa.Integer(), nullable=False),
    sa.Column('episode_key', sa.String(length=256), nullable=False),
    sa.Column('scene_id', sa.String(length=128), nullable=False),
    sa.Column('curvature', sa.String(length=16), nullable=False),
    sa.Column('difficulty', sa.String(length=16), nullable=False),
    sa.Column('record', sa.JSON(), nullable=False),
    sa.Column('state', sa.String(length=16), nullable=False),
    sa.Column('attempts', sa.Integer(), nullable=False),
    sa.Column('last_error', sa.Text(), nullable=True),
    sa.Column('lease_id', sa.String(length=64), nullable=True),
    sa.Column('sim_worker', sa.String(length=256), nullable=True),
    sa.Column('agent_worker', sa.String(length=256), nullable=True),
    sa.Column('leased_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('lease_expires_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_episode_tasks_job_id_jobs'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_episode_tasks')),
    sa.UniqueConstraint('job_id', 'episode_key', name=op.f('uq_episode_tasks_job_id_episode_key')),
    sa.UniqueConstraint('lease_id', name=op.f('uq_episode_tasks_lease_id'))
    )
    with op.batch_alter_table('episode_tasks', schema=None) as batch_op:
        batch_op.create_index('ix_episode_tasks_job_state', ['job_id', 'state', 'position'], unique=False)

    op.create_table('interventions',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('job_id', sa.Integer(), nullable=False),
    sa.Column('episode_key', sa.String(length=256), nullable=False),
    sa.Column('node_id', sa.Integer(), nullable=False),
    sa.Column('kind', sa.String(length=16), nullable=False),
    sa.Column('source', sa.String(length=16), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('delivered', sa.Boolean(), nullable=False),
    sa.Column('delivered_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_interventions_job_id_jobs'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_interventions'))
    )
    with op.batch_alter_table('interventions', schema=None) as batch_op:
        batch_op.create_index('ix_interventions_job_episode', ['job_id', 'episode_key'], unique=False)

    op.create_table('results',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('job_id', sa.Integer(), nullable=False),
    sa.Column('task_id', sa.Integer(), nullable=False),
    sa.Column('episode_key', sa.String(length=256), nullable=False),
    sa.Column('scene_id', sa.String(length=128), nullable=False),
    sa.Column('curvature', sa.String(length=16), nullable=False),
    sa.Column('difficulty', sa.String(length=16), nullable=False),
    sa.Column('success', sa.Float(), nullable=False),
    sa.Column('spl', sa.Float(), nullable=False),
    sa.Column('soft_spl', sa.Float(), nullable=False),
    sa.Column('distance_to_goal', sa.Float(), nullable=True),
    sa.Column('euclidean_to_goal', sa.Float(), nullable=True),
    sa.Column('num_steps', sa.Integer(), nullable=False),
    sa.Column('collisions', sa.Integer(), nullable=False),
    sa.Column('path_length', sa.Float(), nullable=False),
    sa.Column('length_shortest', sa.Float(), nullable=False),
    sa.Column('stopped', sa.Boolean(), nullable=False),
    sa.Column('trajectory', sa.JSON(), nullable=False),
    sa.Column('lease_id', sa.String(length=64), nullable=True),
    sa.Column('sim_worker', sa.String(length=256), nullable=True),
    sa.Column('agent_worker', sa.String(length=256), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_results_job_id_jobs'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['task_id'], ['episode_tasks.id'], name=op.f('fk_results_task_id_episode_tasks'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_results')),
    sa.UniqueConstraint('job_id', 'episode_key', name=op.f('uq_results_job_id_episode_key')),
    sa.UniqueConstraint('task_id', name=op.f('uq_results_task_id'))
    )
    with op.batch_alter_table('results', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_results_job_id'), ['job_id'], unique=False)



def downgrade() -> None:
    with op.batch_alter_table('results', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_results_job_id'))

    op.drop_table('results')
    with op.batch_alter_table('interventions', schema=None) as batch_op:
        batch_op.drop_index('ix_interventions_job_episode')

    op.drop_table('interventions')
    with op.batch_alter_table('episode_tasks', schema=None) as batch_op:
        batch_op.drop_index('ix_episode_tasks_job_state')

    op.drop_table('episode_tasks')
    op.drop_table('workers')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_jobs_state'))

    op.drop_table('jobs')
