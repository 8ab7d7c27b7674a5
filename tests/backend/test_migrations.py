"""The migrations build exactly the models' schema on both databases, and run down and up again."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from backend.core.db import Base, engine_for
from backend.core.migrate import downgrade, upgrade


def test_migrations_match_the_models(database_url: str) -> None:
    with engine_for(database_url).connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        assert compare_metadata(context, Base.metadata) == []


def test_downgrade_to_base_and_back(database_url: str) -> None:
    downgrade(database_url, "base")
    upgrade(database_url)
    with engine_for(database_url).connect() as connection:
        assert MigrationContext.configure(connection).get_current_revision() == "0007"
