"""merge candidates say which kind of registration they were decided on

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-13 14:00:00.000000
"""
from alembic import op
import sqlalchemy as sa


revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    # "upright" or "free"; rows recorded before this revision stay NULL (not known)
    with op.batch_alter_table('merge_candidates', schema=None) as batch_op:
        batch_op.add_column(sa.Column('registration', sa.String(length=20), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('merge_candidates', schema=None) as batch_op:
        batch_op.drop_column('registration')
