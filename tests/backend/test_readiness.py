"""GET /health?deep=true: the database, the broker, the workers and every robot's bridge, checked at once.

Against the real PostgreSQL (and SQLite) and Redis, and against ones that are not there (a port where
nothing listens), whose checks must fail fast, name themselves and never show a password.
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url

from backend.api.readiness import check_readiness
from backend.core.celery_app import QUEUE_BUILDS, get_celery
from backend.core.config import Settings
from backend.core.migrate import downgrade, upgrade
from backend.main import create_app
from tests.backend.conftest import Api, make_robot, make_settings, staff
from tests.conftest import POSTGRES_URL, REDIS_URL


@pytest.fixture
def listening_port() -> Iterator[int]:
    """A TCP port that accepts connections (the kernel completes them from the backlog), like a bridge."""
    with socket.create_server(("127.0.0.1", 0)) as server:
        server.listen(16)
        yield server.getsockname()[1]


def closed_port() -> int:
    with socket.create_server(("127.0.0.1", 0)) as server:
        return server.getsockname()[1]  # closed when the block ends: nothing listens there afterwards


def deep(api: Api, query: str = "") -> tuple[int, dict, float]:
    """The probe as a researcher sees it (with every check's details)."""
    token = staff(api, "researcher")
    started = time.perf_counter()
    response = api.get(f"/health?deep=true{query}", token)
    return response.status_code, response.json(), time.perf_counter() - started


def anonymous_probe(client: TestClient, settings: Settings, query: str = "") -> tuple[int, dict, float]:
    """The probe with no login (it gets the outcome only), and the report it stands for, from
    ``check_readiness`` (what `crowdgrasp health` prints): an unusable database can check no login."""
    started = time.perf_counter()
    response = client.get(f"/api/v1/health?deep=true{query}")
    elapsed = time.perf_counter() - started
    report = asyncio.run(check_readiness(settings, workers="workers=true" in query, robots="robots=false" not in query))
    assert response.json() == {"status": report.status}, response.text
    return response.status_code, report.model_dump(mode="json"), elapsed


def test_ready_when_database_broker_and_robots_answer(api: Api, listening_port: int) -> None:
    api.settings.broker_url = REDIS_URL
    admin = staff(api, "admin")
    robot = api.post("/robots", admin, json={"name": "pr2-live", "kind": "sim",
                                             "bridge_url": f"ws://127.0.0.1:{listening_port}"}).json()
    assert api.post("/robot/heartbeat", robot["token"], json={"sim_rate_hz": 240.0, "spooled_records": 0,
                                                              "connected_clients": 0}).status_code == 200
    status, body, _ = deep(api)
    assert status == 200, body
    assert body["status"] == "ready" and body["failed"] == [] and body["detail"] == "ready"
    assert body["database"]["ok"] and body["database"]["revision"] and body["database"]["latency_ms"] >= 0
    assert body["broker"]["ok"] and set(body["broker"]["queues"]) == {"builds", "registration", "recognition"}
    [live] = body["robots"]
    assert live["robot_id"] == robot["id"] and live["ok"] and live["heartbeat_age_seconds"] < 30
    assert body["workers"] is None
    # the liveness probe is unchanged: it answers at once and touches nothing
    assert api.get("/health").json() == {"status": "ok"}
    # robots=false leaves them out (what a load balancer asks)
    assert deep(api, "&robots=false")[1]["robots"] is None
    # anyone else (a load balancer, a participant) learns the outcome only: no robots, no addresses
    anonymous = api.get("/health?deep=true")
    assert anonymous.status_code == 200 and anonymous.json() == {"status": "ready"}
    participant = api.post("/auth/guest").json()["access_token"]
    api.client.cookies.clear()
    assert api.get("/health?deep=true", participant).json() == {"status": "ready"}


def test_each_failure_is_named_with_its_reason_and_fast(api: Api, listening_port: int) -> None:
    api.settings.broker_url = f"redis://:broker-pw@127.0.0.1:{closed_port()}/0"
    admin = staff(api, "admin")
    down = make_robot(api, admin, "pr2-down")
    api.patch(f"/robots/{down['id']}", admin, json={"bridge_url": f"ws://127.0.0.1:{closed_port()}"})
    mute = api.post("/robots", admin, json={"name": "pr2-mute", "kind": "sim",
                                            "bridge_url": f"ws://127.0.0.1:{listening_port}"}).json()
    status, body, elapsed = deep(api)
    assert status == 503, body
    assert body["status"] == "not ready"
    assert body["failed"] == ["broker", f"robot {down['id']} (pr2-down)", f"robot {mute['id']} (pr2-mute)"]
    assert body["database"]["ok"]
    assert not body["broker"]["ok"] and "broker" in body["broker"]["detail"]
    robots = {r["name"]: r for r in body["robots"]}
    assert "refused" in robots["pr2-down"]["detail"].lower() or "connect" in robots["pr2-down"]["detail"].lower()
    assert "never sent a heartbeat" in robots["pr2-mute"]["detail"]
    assert "broker-pw" not in str(body)
    assert elapsed < 5, f"the probe took {elapsed:.1f} s"


def test_workers_check_fails_within_its_timeout_when_none_consumes(tmp_path: Path) -> None:
    """The embedded broker with nobody consuming: its queue length shows the waiting task, and the
    workers check gives up after its few seconds."""
    settings = make_settings(f"sqlite:///{tmp_path / 'db.sqlite'}", tmp_path)
    upgrade(settings.sqlalchemy_url)
    get_celery(settings).send_task("worker.tasks.ping", queue=QUEUE_BUILDS)  # creates the broker's tables
    with TestClient(create_app(settings, run_reaper=False)) as client:
        status, body, elapsed = anonymous_probe(client, settings, "&workers=true")
    assert status == 503 and body["failed"] == ["workers"], body
    assert "no worker answered on builds, registration, recognition within" in body["workers"]["detail"]
    assert body["workers"]["queues"] == {"builds": False, "registration": False, "recognition": False}
    assert elapsed < 6, f"the probe took {elapsed:.1f} s"
    assert body["broker"]["ok"] and body["broker"]["queues"]["builds"] >= 1
    assert body["robots"] == []


@pytest.mark.slow
@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)  # one real worker is enough
def test_a_worker_on_every_queue_makes_the_workers_check_pass(worker_api: Api) -> None:
    status, body, _ = deep(worker_api, "&workers=true&robots=false")
    assert status == 200, body
    assert body["workers"]["ok"] and body["workers"]["queues"] == {"builds": True, "registration": True,
                                                                    "recognition": True}


def test_unreachable_database_fails_fast_without_showing_its_password(tmp_path: Path) -> None:
    url = make_url(POSTGRES_URL).set(password="db-secret-pw", port=closed_port()).render_as_string(hide_password=False)
    settings = make_settings(url, tmp_path, broker_url=REDIS_URL, result_backend=REDIS_URL)
    with TestClient(create_app(settings, run_reaper=False)) as client:
        status, body, elapsed = anonymous_probe(client, settings)
    assert status == 503 and body["failed"] == ["database"], body
    assert body["database"]["detail"] and body["broker"]["ok"] and body["robots"] == []
    assert "db-secret-pw" not in str(body)
    assert elapsed < 4, f"the probe took {elapsed:.1f} s"


def test_a_database_behind_the_code_is_not_ready(tmp_path: Path) -> None:
    settings = make_settings(f"sqlite:///{tmp_path / 'old.sqlite'}", tmp_path, broker_url=REDIS_URL)
    upgrade(settings.sqlalchemy_url)
    downgrade(settings.sqlalchemy_url, "-1")
    with TestClient(create_app(settings, run_reaper=False)) as client:
        status, body, _ = anonymous_probe(client, settings)
    assert status == 503 and body["failed"] == ["database"], body
    assert "crowdgrasp db upgrade" in body["database"]["detail"]


def test_a_missing_sqlite_database_is_reported_not_created(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.sqlite"
    settings = make_settings(f"sqlite:///{missing}", tmp_path, broker_url=REDIS_URL)
    with TestClient(create_app(settings, run_reaper=False)) as client:
        status, body, _ = anonymous_probe(client, settings)
    assert status == 503 and body["failed"] == ["database"], body
    assert "does not exist" in body["database"]["detail"] and not missing.exists()


def test_a_broker_that_accepts_but_never_answers_is_given_up_on(api: Api, listening_port: int) -> None:
    """A hung server (the connection opens, PING gets no reply) costs the probe its timeout, no more."""
    api.settings.broker_url = f"redis://127.0.0.1:{listening_port}/0"
    status, body, elapsed = deep(api, "&robots=false")
    assert status == 503 and body["failed"] == ["broker"], body
    assert "timeout" in body["broker"]["detail"].lower() or "did not answer" in body["broker"]["detail"], body
    assert elapsed < 4, f"the probe took {elapsed:.1f} s"
