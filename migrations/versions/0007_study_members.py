"""study members (ownership), robot heartbeats, longer session end reasons

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-15 20:50:00.000000
"""
import sqlalchemy as sa
from alembic import op

import backend.core.db

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('study_members',
    sa.Column('study_id', sa.Integer(), nullable=False),
    sa.Column('user_id', sa.Integer(), nullable=False),
    sa.Column('added_at', backend.core.db.UTCDateTime(), nullable=False),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['user_id'], ['users.id'], ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('study_id', 'user_id')
    )
    with op.batch_alter_table('study_members', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_study_members_user_id'), ['user_id'], unique=False)
    with op.batch_alter_table('studies', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_studies_owner_id'), ['owner_id'], unique=False)
    # What each bridge last reported in its heartbeat; NULL until the first one.
    with op.batch_alter_table('robots', schema=None) as batch_op:
        batch_op.add_column(sa.Column('last_heartbeat_at', backend.core.db.UTCDateTime(), nullable=True))
        batch_op.add_column(sa.Column('sim_rate_hz', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('spooled_records', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('connected_clients', sa.Integer(), nullable=True))
    # Room for a researcher's reason after the machine-readable cause.
    with op.batch_alter_table('sessions', schema=None) as batch_op:
        batch_op.alter_column('end_reason', existing_type=sa.String(length=40), type_=sa.String(length=300),
                              existing_nullable=True)


def downgrade() -> None:
    with op.batch_alter_table('sessions', schema=None) as batch_op:
        batch_op.alter_column('end_reason', existing_type=sa.String(length=300), type_=sa.String(length=40),
                              existing_nullable=True)
    with op.batch_alter_table('robots', schema=None) as batch_op:
        batch_op.drop_column('connected_clients')
        batch_op.drop_column('spooled_records')
        batch_op.drop_column('sim_rate_hz')
        batch_op.drop_column('last_heartbeat_at')
    with op.batch_alter_table('studies', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_studies_owner_id'))
    with op.batch_alter_table('study_members', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_study_members_user_id'))
    op.drop_table('study_members')
