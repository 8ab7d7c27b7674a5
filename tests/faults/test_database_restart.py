"""PostgreSQL restarted in the middle of a study: while it is down the API answers 503 with a clear
message and Retry-After (``/health`` still at once), the bridge's uploader keeps its grasp records
spooled; once it is back the same API process serves again without a restart, the session reaper
catches up, and every spooled grasp is stored exactly once (checked row by row).

The database is a private cluster (``initdb`` in a temporary folder), never the machine's shared one."""

from __future__ import annotations

import hashlib
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from backend.core.migrate import upgrade
from backend.main import create_app
from backend.models import Grasp, RobotSession, SessionStatus
from robot_bridge.pcd import write_pcd
from robot_bridge.uploader import GraspUploader
from tests.backend.conftest import Api, World, live_slot, make_condition, make_robot, make_settings, register
from tests.backend.test_grasps import live_world, metadata
from tests.faults.servers import PrivatePostgres
from tests.integration.test_bridge_to_backend import LiveBackend, LoopThread, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


@pytest.fixture
def postgres() -> Iterator[PrivatePostgres]:
    try:
        server = PrivatePostgres()
    except RuntimeError as exc:
        pytest.skip(f"cannot start a private PostgreSQL cluster here: {exc}")
    try:
        server.start()
        yield server
    finally:
        server.remove()


def _cloud(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    return write_pcd(rng.normal(0, 0.03, (400, 3)) + [0.6, 0.0, 0.75], rng.integers(0, 256, (400, 3)).astype(np.uint8))


def test_api_and_uploader_ride_out_a_postgres_restart(postgres: PrivatePostgres, tmp_path: Path) -> None:
    upgrade(postgres.url)
    settings = make_settings(postgres.url, tmp_path / "data", session_reaper_interval_seconds=0.5,
                             db_pool_timeout_seconds=2.0)
    app = create_app(settings)
    live = LiveBackend(app)
    live.start()
    loop = LoopThread()
    try:
        with TestClient(app) as client:
            client.cookies.clear()
            api = Api(client, settings, app)
            w, participant, session_id = live_world(api)
            # a second robot's participant whose session runs out while the database is down
            other = register(api, "second@example.org")
            robot = make_robot(api, w.admin, "pr2-b")
            second = World(w.admin, w.researcher, robot, w.study, make_condition(api, w.researcher, w.study["id"], robot["id"], "teleop-b"))
            begun = api.post(f"/appointments/{live_slot(api, second, other, seconds_left=3)}/begin", other)
            assert begun.status_code == 200, begun.text
            short_session = begun.json()["session_id"]
            uploader = GraspUploader(tmp_path / "spool", live.url, w.robot["token"], retry_initial_s=0.2, retry_max_s=1.0)
            loop.call(uploader.start)
            clouds = {}

            def spool(seed: int, label: str) -> str:
                key = loop.call(lambda: uploader.capture(metadata(raw_label=label), _cloud(seed)))
                loop.call(lambda: uploader.update(key, ready=True, closed=True))
                clouds[key] = _cloud(seed)
                return key

            spool(1, "mug")
            assert wait_for(lambda: uploader.pending() == [], timeout=10)

            postgres.stop()
            http = httpx.Client(base_url=f"{live.url}/api/v1", timeout=10)
            started = time.monotonic()
            down = http.get(f"/studies/{w.study['id']}", headers={"Authorization": f"Bearer {participant}"})
            assert down.status_code == 503 and down.headers.get("retry-after"), down.text
            assert "database" in down.json()["detail"] and time.monotonic() - started < 8, down.json()
            health_started = time.monotonic()
            assert http.get("/health").json() == {"status": "ok"} and time.monotonic() - health_started < 1
            later = [spool(2, "bowl"), spool(3, "tin")]
            time.sleep(1.5)  # the uploader tries, gets 503s, keeps both records
            assert sorted(uploader.pending()) == sorted(later)

            postgres.start()
            assert wait_for(lambda: http.get(f"/studies/{w.study['id']}",
                                             headers={"Authorization": f"Bearer {participant}"}).status_code == 200,
                            timeout=15)
            assert wait_for(lambda: uploader.pending() == [], timeout=15)
            assert not (tmp_path / "spool" / "rejected").exists()
            loop.run(uploader.stop())

            with api.session() as db:
                grasps = list(db.scalars(select(Grasp).order_by(Grasp.id)))
                assert sorted(g.idempotency_key for g in grasps) == sorted(clouds), "each spooled grasp once"
                for grasp in grasps:
                    assert grasp.session_id == session_id and grasp.study_id == w.study["id"]
                    assert grasp.cloud_sha256 == hashlib.sha256(clouds[grasp.idempotency_key]).hexdigest()
                assert sorted(g.raw_label or "" for g in grasps) == ["bowl", "mug", "tin"]
                # the reaper ran on through the outage and ended the session whose time was up
                assert wait_for(lambda: db.get(RobotSession, short_session, populate_existing=True).status == SessionStatus.ended,
                                timeout=10)
            score = api.get(f"/sessions/{session_id}", participant).json()["score"]
            assert score == 3 * settings.points_per_grasp
    finally:
        loop.close()
        live.stop()
        from backend.core.db import engine_for

        engine_for(postgres.url).dispose()
