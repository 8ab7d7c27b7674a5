"""``crowdgrasp serve --robots R``: robots 2…R registered beside the seeded one, their credentials
re-issued on every start; the options that cannot go together refused before anything starts."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner
from sqlalchemy import select

from backend.cli import seed, seed_more_robots, serve
from backend.core.config import Settings
from backend.core.db import session_scope
from backend.core.migrate import upgrade
from backend.core.security import token_digest
from backend.models import Robot, RobotKind


def test_more_robots_are_registered_once_and_get_fresh_credentials_on_each_start(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    upgrade(settings.sqlalchemy_url)
    _, _, first_id, _, _ = seed(settings, "ws://127.0.0.1:9090")
    urls = ["ws://127.0.0.1:9091", "ws://127.0.0.1:9092"]
    issued = seed_more_robots(settings, urls)
    again = seed_more_robots(settings, urls)
    with session_scope(settings.sqlalchemy_url) as session:
        robots = list(session.scalars(select(Robot).order_by(Robot.id)))
        rows = [(r.id, r.name, r.kind, r.bridge_url, r.token_hash, r.secret) for r in robots]
    assert [(name, kind, url) for _, name, kind, url, _, _ in rows] == [
        ("sim-pr2", RobotKind.sim, "ws://127.0.0.1:9090"), ("sim-pr2-2", RobotKind.sim, urls[0]),
        ("sim-pr2-3", RobotKind.sim, urls[1])]
    assert [robot_id for robot_id, _, _ in issued] == [robot_id for robot_id, _, _ in again] == [r[0] for r in rows[1:]]
    assert first_id == rows[0][0]
    # the stored credentials are the latest ones issued (the bridges started now carry them), never the first
    for (_, token, secret), (_, old_token, old_secret), row in zip(again, issued, rows[1:]):
        assert (row[4], row[5]) == (token_digest(token), secret)
        assert token != old_token and secret != old_secret
    assert seed_more_robots(settings, []) == []


def test_robots_and_demo_study_refuse_what_cannot_go_with_them(tmp_path: Path) -> None:
    runner = CliRunner()
    for args, why in ((["--robots", "2", "--no-bridge"], "--robots"), (["--robots", "2", "--ros2"], "--robots"),
                      (["--demo-study", "2", "--no-bridge"], "--demo-study")):
        result = runner.invoke(serve, [*args, "--data-dir", str(tmp_path)])
        assert result.exit_code == 2 and why in result.output, (args, result.output)
    assert not (tmp_path / "crowdgrasp.db").exists()  # refused before anything was set up
