"""canonical objects belong to a study; a guest's upload volume is counted

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-22 11:00:00.000000

Until 0007 a canonical object was global: any researcher could rename it or pull another study's
records onto it. Each object now belongs to one study. An object is moved into the study whose
records (grasps, models) use it; one used by several studies is copied into each, and every record
and model is pointed at its own study's copy, so every mapping is kept. An object nothing uses yet
was wanted by every study, so it is copied into each study (and stays without one when there is no
study). Records without a study keep objects without one.

``users.uploaded_bytes`` counts what a guest account has uploaded in all, in the database so that the
bound holds across API processes and restarts.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

import backend.core.db

revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None

UNNAMED = {"uq": "uq_%(table_name)s_%(column_0_name)s"}  # names SQLite's unnamed unique(name) for batch mode
OBJECTS = sa.table('objects', sa.column('id', sa.Integer), sa.column('study_id', sa.Integer), sa.column('name', sa.String),
                   sa.column('description', sa.Text), sa.column('aliases', sa.JSON),
                   sa.column('created_at', backend.core.db.UTCDateTime))


def _scopes(connection: sa.Connection, object_id: int) -> list[int | None]:
    """The studies whose grasps or models use the object (None for those with no study)."""
    rows = connection.execute(sa.text(
        "SELECT study_id FROM grasps WHERE object_id = :o UNION SELECT study_id FROM object_models WHERE object_id = :o"),
        {"o": object_id}).scalars().all()
    return sorted(set(rows), key=lambda s: (s is None, s or 0))


def _scope_match(study_id: int | None) -> str:
    return "study_id IS NULL" if study_id is None else "study_id = :s"


def _move_into_studies(connection: sa.Connection) -> None:
    studies = connection.execute(sa.text("SELECT id FROM studies ORDER BY id")).scalars().all()
    objects = connection.execute(sa.select(OBJECTS).order_by(OBJECTS.c.id)).all()
    for obj in objects:
        scopes = _scopes(connection, obj.id) or list(studies) or [None]
        first, *others = scopes
        connection.execute(sa.text("UPDATE objects SET study_id = :s WHERE id = :o"), {"s": first, "o": obj.id})
        for study_id in others:
            copy = connection.execute(sa.insert(OBJECTS).values(
                study_id=study_id, name=obj.name, description=obj.description, aliases=obj.aliases,
                created_at=obj.created_at).returning(OBJECTS.c.id)).scalar_one()
            for table in ("grasps", "object_models"):
                connection.execute(sa.text(
                    f"UPDATE {table} SET object_id = :copy WHERE object_id = :o AND {_scope_match(study_id)}"),
                    {"copy": copy, "o": obj.id, "s": study_id})


def upgrade() -> None:
    connection = op.get_bind()
    # PostgreSQL named it objects_name_key; SQLite left it unnamed (or named it so on a downgrade)
    unique_name = next((u["name"] for u in sa.inspect(connection).get_unique_constraints('objects')
                        if u["column_names"] == ["name"] and u["name"]), "uq_objects_name")
    with op.batch_alter_table('objects', schema=None, naming_convention=UNNAMED) as batch_op:
        batch_op.add_column(sa.Column('study_id', sa.Integer(), nullable=True))
        batch_op.drop_constraint(unique_name, type_='unique')
        batch_op.create_foreign_key('fk_objects_study_id_studies', 'studies', ['study_id'], ['id'], ondelete='CASCADE')
        batch_op.create_index(batch_op.f('ix_objects_study_id'), ['study_id'], unique=False)
    _move_into_studies(connection)
    with op.batch_alter_table('objects', schema=None) as batch_op:
        batch_op.create_unique_constraint('uq_objects_study_name', ['study_id', 'name'])
    with op.batch_alter_table('users', schema=None) as batch_op:
        batch_op.add_column(sa.Column('uploaded_bytes', sa.BigInteger(), server_default=sa.text('0'), nullable=False))


def downgrade() -> None:
    with op.batch_alter_table('users', schema=None) as batch_op:
        batch_op.drop_column('uploaded_bytes')
    connection = op.get_bind()
    # one global object per name again: the copies fold into the oldest, and their records follow it
    rows = connection.execute(sa.text("SELECT id, name FROM objects ORDER BY id")).all()
    keep: dict[str, int] = {}
    for row in rows:
        if row.name not in keep:
            keep[row.name] = row.id
            continue
        for table in ("grasps", "object_models"):
            connection.execute(sa.text(f"UPDATE {table} SET object_id = :k WHERE object_id = :o"),
                               {"k": keep[row.name], "o": row.id})
        connection.execute(sa.text("DELETE FROM objects WHERE id = :o"), {"o": row.id})
    with op.batch_alter_table('objects', schema=None) as batch_op:
        batch_op.drop_constraint('uq_objects_study_name', type_='unique')
        batch_op.drop_index(batch_op.f('ix_objects_study_id'))
        batch_op.drop_constraint('fk_objects_study_id_studies', type_='foreignkey')
        batch_op.drop_column('study_id')
        batch_op.create_unique_constraint('objects_name_key', ['name'])
