"""Backend tests run against real databases: every test that takes ``api`` runs on SQLite and PostgreSQL."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import psycopg
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text
from sqlalchemy.engine import make_url

from backend.core.config import Settings
from backend.core.db import Base, engine_for
from backend.core.migrate import upgrade
from backend.main import create_app
from tests.conftest import POSTGRES_URL, REDIS_URL


@contextmanager
def fresh_database(kind: str, tmp_path_factory: pytest.TempPathFactory, prefix: str = "test") -> Iterator[str]:
    """A new, migrated database of this kind ("sqlite" or "postgres"), dropped afterwards (PostgreSQL)."""
    if kind == "sqlite":
        url = f"sqlite:///{tmp_path_factory.mktemp(prefix) / 'test.db'}"
        upgrade(url)
        yield url
        return
    base = make_url(POSTGRES_URL)
    name = f"crowdgrasp_{prefix}_{os.getpid()}_{uuid.uuid4().hex[:6]}"
    admin = base.set(drivername="postgresql").render_as_string(hide_password=False)
    try:
        conn = psycopg.connect(admin, autocommit=True, connect_timeout=5)
    except psycopg.OperationalError as exc:
        pytest.fail(f"PostgreSQL is not reachable at {POSTGRES_URL}: {exc}")
    conn.execute(f'CREATE DATABASE "{name}"')
    url = base.set(database=name).render_as_string(hide_password=False)
    try:
        upgrade(url)
        yield url
    finally:
        engine_for(url).dispose()
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.close()


@pytest.fixture(scope="session", params=["sqlite", "postgres"])
def database_url(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with fresh_database(request.param, tmp_path_factory, "sqlite" if request.param == "sqlite" else "test") as url:
        yield url


def _truncate(url: str) -> None:
    engine = engine_for(url)
    tables = [t.name for t in reversed(Base.metadata.sorted_tables)]
    with engine.begin() as conn:
        if engine.dialect.name == "postgresql":
            conn.execute(text("TRUNCATE " + ", ".join(tables) + " RESTART IDENTITY CASCADE"))
        else:
            for table in tables:
                conn.execute(text(f"DELETE FROM {table}"))


@dataclass
class Api:
    client: TestClient
    settings: Settings
    app: object

    def url(self, path: str) -> str:
        return f"/api/v1{path}"

    def get(self, path: str, token: str | None = None, **kw: object):  # noqa: ANN201
        return self.client.get(self.url(path), headers=_auth(token, kw), **kw)

    def post(self, path: str, token: str | None = None, **kw: object):  # noqa: ANN201
        return self.client.post(self.url(path), headers=_auth(token, kw), **kw)

    def patch(self, path: str, token: str | None = None, **kw: object):  # noqa: ANN201
        return self.client.patch(self.url(path), headers=_auth(token, kw), **kw)

    def put(self, path: str, token: str | None = None, **kw: object):  # noqa: ANN201
        return self.client.put(self.url(path), headers=_auth(token, kw), **kw)

    def delete(self, path: str, token: str | None = None, **kw: object):  # noqa: ANN201
        return self.client.delete(self.url(path), headers=_auth(token, kw), **kw)

    def session(self):  # noqa: ANN201 - a SQLAlchemy session on the test database
        return self.app.state.sessionmaker()  # type: ignore[attr-defined]


def _auth(token: str | None, kw: dict) -> dict:
    headers = dict(kw.pop("headers", {}) or {})
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return headers


def make_settings(database_url: str, data_dir: Path, **overrides: object) -> Settings:
    return Settings(data_dir=data_dir, database_url=database_url,
                    frontend_dist=data_dir / "no-frontend", **overrides)


@pytest.fixture
def api(database_url: str, tmp_path: Path) -> Iterator[Api]:
    _truncate(database_url)
    settings = make_settings(database_url, tmp_path)
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as client:
        # Don't let the cookie jar authenticate requests the test meant to send anonymously.
        client.cookies.clear()
        yield Api(client, settings, app)


def now() -> datetime:
    return datetime.now(UTC)


def iso(value: datetime) -> str:
    return value.isoformat()


# --- builders -----------------------------------------------------------------------------------

def register(api: Api, email: str = "p@example.org", password: str = "participant-pw") -> str:
    response = api.post("/auth/register", json={"email": email, "password": password})
    assert response.status_code == 201, response.text
    api.client.cookies.clear()
    return response.json()["access_token"]


def staff(api: Api, role: str = "researcher", email: str | None = None) -> str:
    from backend.models import Role
    from backend.services import accounts

    email = email or f"{role}-{uuid.uuid4().hex[:6]}@example.org"
    with api.session() as db:
        accounts.create_user(db, email, "staff-password", Role(role))
        db.commit()
    response = api.post("/auth/login", json={"email": email, "password": "staff-password"})
    assert response.status_code == 200, response.text
    api.client.cookies.clear()
    return response.json()["access_token"]


def make_robot(api: Api, admin: str, name: str = "pr2-a") -> dict:
    response = api.post("/robots", admin, json={"name": name, "kind": "sim", "bridge_url": "ws://127.0.0.1:9090"})
    assert response.status_code == 201, response.text
    return response.json()


def make_study(api: Api, researcher: str, **fields: object) -> dict:
    body = {"name": "Grasping", "start_date": iso(now() - timedelta(days=1)), "end_date": iso(now() + timedelta(days=30)),
            "session_minutes": 10, **fields}
    response = api.post("/studies", researcher, json=body)
    assert response.status_code == 201, response.text
    return response.json()


def make_condition(api: Api, researcher: str, study_id: int, robot_id: int, name: str = "teleop") -> dict:
    response = api.post(f"/studies/{study_id}/conditions", researcher,
                        json={"name": name, "interface": "teleop", "robot_id": robot_id})
    assert response.status_code == 201, response.text
    return response.json()


@dataclass
class World:
    """A researcher, an admin, one robot, one study with one condition."""

    admin: str
    researcher: str
    robot: dict
    study: dict
    condition: dict


def make_world(api: Api, **study_fields: object) -> World:
    admin = staff(api, "admin")
    researcher = staff(api, "researcher")
    robot = make_robot(api, admin)
    study = make_study(api, researcher, **study_fields)
    condition = make_condition(api, researcher, study["id"], robot["id"])
    return World(admin, researcher, robot, study, condition)


def live_slot(api: Api, world: World, user_token: str, seconds_left: float = 600, started_ago: float = 60) -> int:
    """Insert a slot that is running now and book it for the user (booking refuses started slots,
    so the test writes the rows directly). Returns the appointment id."""
    from backend.models import Appointment, AppointmentStatus, Slot

    me = api.get("/users/me", user_token).json()
    with api.session() as db:
        slot = Slot(condition_id=world.condition["id"], study_id=world.study["id"], robot_id=world.robot["id"],
                    start=now() - timedelta(seconds=started_ago), end=now() + timedelta(seconds=seconds_left))
        db.add(slot)
        db.flush()
        appointment = Appointment(slot_id=slot.id, study_id=world.study["id"], user_id=me["id"],
                                  status=AppointmentStatus.booked, slot_claim=slot.id)
        db.add(appointment)
        db.commit()
        return appointment.id


def table_counts(api: Api) -> dict[str, int]:
    with api.session() as db:
        return {t.name: db.execute(text(f"SELECT COUNT(*) FROM {t.name}")).scalar_one() for t in Base.metadata.sorted_tables
                if t.name != "login_attempts"}


# --- a real Celery worker ----------------------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[2]


@contextmanager
def running_worker(api: Api, env: dict[str, str]) -> Iterator[None]:
    """A real ``crowdgrasp worker`` process for the test's platform, until the block ends."""
    worker = subprocess.Popen([sys.executable, "-m", "crowdgrasp.cli", "worker", "--concurrency", "1",
                               "--loglevel", "WARNING"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 60
        while api.get("/health?workers=true").json().get("workers") != "ok":
            assert time.time() < deadline and worker.poll() is None, worker.stderr.read().decode()[-3000:]
        yield
    finally:
        worker.terminate()
        worker.wait(timeout=30)


@pytest.fixture
def worker_api(api: Api, database_url: str) -> Iterator[Api]:
    """The platform with a real Celery worker on Redis and the test database."""
    api.settings.broker_url = REDIS_URL
    api.settings.result_backend = REDIS_URL
    env = {**os.environ, "CROWDGRASP_DATA_DIR": str(api.settings.data_dir), "CROWDGRASP_DATABASE_URL": database_url,
           "CROWDGRASP_BROKER_URL": REDIS_URL, "CROWDGRASP_RESULT_BACKEND": REDIS_URL}
    with running_worker(api, env):
        yield api


def wait_for_job(api: Api, token: str, job_id: int, limit_s: float = 240) -> dict:
    """Poll ``GET /jobs/{id}`` until the job ends; the job, with the progress values seen on the way."""
    deadline = time.time() + limit_s
    seen_progress = set()
    while time.time() < deadline:
        job = api.get(f"/jobs/{job_id}", token).json()
        seen_progress.add(round(job["progress"], 2))
        if job["status"] in ("succeeded", "failed"):
            job["seen_progress"] = sorted(seen_progress)
            return job
        time.sleep(0.3)
    raise AssertionError(f"job {job_id} still {job['status']} after {limit_s} s: {job}")
