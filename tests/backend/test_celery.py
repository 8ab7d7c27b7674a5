"""A real Celery worker answers through both transports: the embedded SQLite one and Redis."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.core.config import Settings
from backend.core.migrate import upgrade
from backend.main import create_app
from tests.conftest import REDIS_URL

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]


def _staff_token(app: object, client: TestClient) -> str:
    from backend.models import Role
    from backend.services import accounts

    with app.state.sessionmaker() as db:  # type: ignore[attr-defined]
        accounts.create_user(db, "researcher@example.org", "staff-password", Role.researcher)
        db.commit()
    login = client.post("/api/v1/auth/login", json={"email": "researcher@example.org", "password": "staff-password"})
    client.cookies.clear()
    return str(login.json()["access_token"])


@pytest.mark.parametrize("transport", ["embedded", "redis"])
def test_worker_answers_health_check(transport: str, tmp_path: Path) -> None:
    env = {"CROWDGRASP_DATA_DIR": str(tmp_path)}
    if transport == "redis":
        env |= {"CROWDGRASP_BROKER_URL": REDIS_URL, "CROWDGRASP_RESULT_BACKEND": REDIS_URL}
    settings = Settings(data_dir=tmp_path, broker_url=env.get("CROWDGRASP_BROKER_URL"),
                        result_backend=env.get("CROWDGRASP_RESULT_BACKEND"), frontend_dist=tmp_path / "none")
    upgrade(settings.sqlalchemy_url)  # a staff login reads who answered
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as client:
        assert client.get("/api/v1/health").json() == {"status": "ok"}
        if transport == "embedded":  # nobody consumes yet: the check says so instead of hanging
            assert client.get("/api/v1/health?workers=true").json() == {"status": "ok", "workers": "unreachable"}
        worker = subprocess.Popen([sys.executable, "-m", "crowdgrasp.cli", "worker", "--concurrency", "1",
                                   "--loglevel", "WARNING"], cwd=ROOT, env={**os.environ, **env},
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            deadline = time.time() + 60
            answer: dict = {}
            while time.time() < deadline:
                answer = client.get("/api/v1/health?workers=true").json()
                if answer.get("workers") == "ok":
                    break
                assert worker.poll() is None, worker.stderr.read().decode()[-2000:]
            assert answer.get("workers") == "ok", answer
            assert "answered_by" not in answer  # which worker answered is for staff only
            staff = client.get("/api/v1/health?workers=true", headers={"Authorization": f"Bearer {_staff_token(app, client)}"})
            answered_by = staff.json()["answered_by"]
            assert answered_by["worker"] == socket.gethostname() and answered_by["pid"] > 0
        finally:
            worker.terminate()
            worker.wait(timeout=20)
