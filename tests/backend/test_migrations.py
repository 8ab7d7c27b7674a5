"""The migrations build exactly the models' schema on both databases, and run down and up again."""

from __future__ import annotations

from pathlib import Path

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


def test_upgrade_keeps_every_row(tmp_path: Path) -> None:
    """A populated embedded database upgraded from 0006 keeps every row and reference: SQLite's batch
    migrations recreate tables, and a DROP TABLE with foreign keys on would delete the rows that reference it."""
    url = f"sqlite:///{tmp_path / 'old.db'}"
    upgrade(url, "0006")
    now = "2026-01-01 10:00:00"
    statements = [
        "INSERT INTO users (id, email, display_name, role, is_active, is_anonymous, tutorial_done, created_at) "
        f"VALUES (1, 'p@example.org', 'P', 'participant', 1, 0, 1, '{now}')",
        f"INSERT INTO robots (id, name, kind, bridge_url, secret, token_hash, description, created_at) "
        f"VALUES (1, 'sim', 'sim', 'ws://127.0.0.1:9090', 's', 'h', '', '{now}')",
        "INSERT INTO studies (id, name, description, start_date, end_date, session_minutes, anonymous_allowed, "
        f"on_the_fly_allowed, parallel_allowed, repeatable, owner_id, created_at) VALUES (1, 'S', '', '{now}', "
        f"'2027-01-01 00:00:00', 10, 0, 1, 0, 0, NULL, '{now}')",
        "INSERT INTO conditions (id, study_id, name, interface, robot_id) VALUES (1, 1, 'c', 'teleop', 1)",
        f"INSERT INTO slots (id, condition_id, study_id, robot_id, start, \"end\", on_the_fly) VALUES (1, 1, 1, 1, "
        f"'{now}', '2026-01-01 10:10:00', 0)",
        f"INSERT INTO appointments (id, slot_id, study_id, user_id, status, slot_claim, created_at) VALUES "
        f"(1, 1, 1, 1, 'completed', 1, '{now}')",
        f"INSERT INTO sessions (id, appointment_id, study_id, condition_id, robot_id, user_id, status, started_at, "
        f"end_reason) VALUES (1, 1, 1, 1, 1, 1, 'ended', '{now}', 'time_up')",
        f"INSERT INTO session_logs (id, session_id, type, label, entry, created_at) VALUES "
        f"(1, 1, 'string', 'l', 'e', '{now}')",
        f"INSERT INTO session_grants (rand, session_id, robot_id, issued_at) VALUES ('r', 1, 1, '{now}')",
        "INSERT INTO grasps (id, session_id, study_id, robot_id, source, created_at, captured_at, raw_label, "
        "cloud_sha256, cloud_format, cloud_points, cloud_has_color, sensor_frame, arm, success, bonus_points, extra) "
        f"VALUES (1, 1, 1, 1, 'robot', '{now}', '{now}', 'mug', 'abc', 'pcd', 100, 1, 'f', 'right', 1, 0, '{{}}')",
    ]
    engine = engine_for(url)
    with engine.begin() as connection:
        for statement in statements:
            connection.exec_driver_sql(statement)
    upgrade(url)
    with engine.connect() as connection:
        assert connection.exec_driver_sql("SELECT session_id FROM grasps").scalar_one() == 1
        assert connection.exec_driver_sql("SELECT count(*) FROM session_logs").scalar_one() == 1
        assert connection.exec_driver_sql("SELECT count(*) FROM session_grants").scalar_one() == 1
        assert connection.exec_driver_sql("SELECT end_reason FROM sessions").scalar_one() == "time_up"
        assert connection.exec_driver_sql("SELECT count(*) FROM conditions").scalar_one() == 1
        assert connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall() == []
    engine.dispose()
