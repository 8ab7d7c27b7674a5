"""The migrations build exactly the models' schema on both databases, and run down and up again."""

from __future__ import annotations

from pathlib import Path

import pytest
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
        assert MigrationContext.configure(connection).get_current_revision() == "0008"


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


@pytest.mark.parametrize("kind", ["sqlite", "postgres"])
def test_0008_moves_global_objects_into_the_studies_that_use_them(kind: str, tmp_path_factory: pytest.TempPathFactory) -> None:
    """Objects were global until 0007: each moves into the study whose records use it, one used by two
    studies is copied into each (every record and model follows its own study's copy), one nobody uses
    yet into every study, and the records of no study keep an object of no study. No mapping is lost."""
    from tests.backend.conftest import fresh_database

    with fresh_database(kind, tmp_path_factory, "objects0008") as url:
        downgrade(url, "0007")
        now = "2026-01-01 10:00:00"
        study = ("INSERT INTO studies (id, name, description, start_date, end_date, session_minutes, anonymous_allowed, "
                 "on_the_fly_allowed, parallel_allowed, repeatable, owner_id, created_at) VALUES ({id}, 'S{id}', '', "
                 f"'{now}', '2027-01-01 00:00:00', 10, false, true, false, false, NULL, '{now}')")
        obj = "INSERT INTO objects (id, name, description, aliases, created_at) VALUES ({id}, '{name}', '', '[\"{alias}\"]', '" + now + "')"
        grasp = ("INSERT INTO grasps (id, study_id, source, created_at, captured_at, raw_label, object_id, cloud_sha256, "
                 "cloud_format, cloud_points, cloud_has_color, sensor_frame, success, bonus_points, extra) VALUES "
                 f"({{id}}, {{study}}, 'import', '{now}', '{now}', '{{label}}', {{object}}, 'abc', 'pcd', 10, true, 'f', true, 0, '{{{{}}}}')")
        model = ("INSERT INTO object_models (id, study_id, label, object_id, blob_sha256, points, views, grasps, active, created_at) "
                 f"VALUES ({{id}}, {{study}}, 'mug', {{object}}, 'abc', 10, '[]', '[]', true, '{now}')")
        engine = engine_for(url)
        with engine.begin() as connection:
            for sql in (study.format(id=1), study.format(id=2), obj.format(id=1, name="mug", alias="tasse"),
                        obj.format(id=2, name="apple", alias="pomme"), obj.format(id=3, name="banana", alias="b"),
                        grasp.format(id=1, study=1, label="mug", object=1), grasp.format(id=2, study=2, label="tasse", object=1),
                        grasp.format(id=3, study="NULL", label="mug", object=1), grasp.format(id=4, study=1, label="apple", object=2),
                        model.format(id=1, study=2, object=1)):
                connection.exec_driver_sql(sql)
            if kind == "postgres":  # the rows above gave their ids: the copies need the sequence past them
                connection.exec_driver_sql("SELECT setval('objects_id_seq', 3)")
        upgrade(url)
        with engine.connect() as connection:
            objects = {(row.study_id, row.name): (row.id, row.aliases) for row in connection.exec_driver_sql(
                "SELECT id, study_id, name, CAST(aliases AS TEXT) AS aliases FROM objects")}
            grasps = dict(connection.exec_driver_sql("SELECT id, object_id FROM grasps").all())
            models = dict(connection.exec_driver_sql("SELECT id, object_id FROM object_models").all())
        engine.dispose()
        assert set(objects) == {(1, "mug"), (2, "mug"), (None, "mug"), (1, "apple"), (1, "banana"), (2, "banana")}
        assert objects[(1, "mug")][0] == 1 and objects[(1, "apple")][0] == 2  # the first user keeps the row
        assert all("tasse" in aliases for (_, name), (_, aliases) in objects.items() if name == "mug")
        assert grasps == {1: objects[(1, "mug")][0], 2: objects[(2, "mug")][0], 3: objects[(None, "mug")][0],
                          4: objects[(1, "apple")][0]}
        assert models == {1: objects[(2, "mug")][0]}
