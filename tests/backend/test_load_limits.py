"""The API under more load than it can take: bounded waits and 503 + Retry-After, never a 500 or a hang.

A real uvicorn server (in a thread) with a tiny pool, admission limit and thread pool, hit by many
concurrent clients; on SQLite and PostgreSQL like every backend test.
"""

from __future__ import annotations

import asyncio
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import uvicorn
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from backend.api.capacity import Ticket
from backend.core.config import Settings
from backend.core.db import pool_limits, sessionmaker_for
from backend.main import create_app
from backend.models import ObjectModelRow, Role
from backend.services import accounts
from tests.backend.conftest import _truncate, make_settings
from tests.conftest import REALDATA, stop_process

CLOUD = REALDATA / "mosd_dev" / "clouds"


@contextmanager
def live_server(database_url: str, data_dir: Path, **overrides: object) -> Iterator[tuple[str, object]]:
    """The platform on a loopback port, served by uvicorn in this process, until the block ends."""
    _truncate(database_url)
    settings = make_settings(database_url, data_dir, web_access_log=False, **overrides)
    app = create_app(settings, run_reaper=False)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "the server did not start"
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}/api/v1", app
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()


def _participant_token(make_session: Callable[[], Session], email: str, role: Role = Role.participant) -> str:
    """A login, made directly in the database (registration speed is not what these tests measure)."""
    with make_session() as db:
        user = accounts.create_user(db, email, None, role, password_hash="unused")
        token, _ = accounts.issue_login_token(db, user, Settings())
        db.commit()
    return token


def _assert_clear_503(response: httpx.Response) -> None:
    assert response.status_code == 503, response.text
    assert int(response.headers["Retry-After"]) >= 1
    assert "retry" in response.json()["detail"]


@contextmanager
def server_process(database_url: str, data_dir: Path, **overrides: object) -> Iterator[str]:
    """``uvicorn backend.asgi:app`` in its own process (so the clients' work does not slow its event
    loop), configured through the environment like a production server."""
    _truncate(database_url)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(2048)
    env = {**os.environ, "CROWDGRASP_DATA_DIR": str(data_dir), "CROWDGRASP_DATABASE_URL": database_url,
           "CROWDGRASP_FRONTEND_DIST": str(data_dir / "no-frontend"),
           **{f"CROWDGRASP_{name.upper()}": str(value) for name, value in overrides.items()}}
    server = subprocess.Popen([sys.executable, "-m", "uvicorn", "backend.asgi:app", "--fd", str(sock.fileno()),
                               "--log-level", "warning", "--no-access-log"], env=env, pass_fds=[sock.fileno()],
                              stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{sock.getsockname()[1]}/api/v1"
    try:
        deadline = time.monotonic() + 30
        while True:
            assert server.poll() is None, server.stderr.read().decode()[-3000:]  # type: ignore[union-attr]
            try:
                if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "the server did not start"
            time.sleep(0.1)
        yield base
    finally:
        stop_process(server, timeout=10)
        sock.close()


def test_saturation_sheds_load_with_503_and_recovers(database_url: str, tmp_path: Path) -> None:
    # 2 requests at a time, 0.05 s of waiting for a turn: 120 concurrent readers are far beyond that
    with server_process(database_url, tmp_path, db_pool_size=3, db_max_overflow=0, web_max_concurrent_requests=2,
                        web_threads=4, web_admission_wait_seconds=0.05, db_pool_timeout_seconds=2) as base:
        make_session = sessionmaker_for(database_url)
        tokens = [_participant_token(make_session, f"p{i}-{uuid.uuid4().hex[:6]}@example.org") for i in range(40)]

        async def hammer() -> tuple[list[httpx.Response], list[float]]:
            async with httpx.AsyncClient(base_url=base, timeout=10,
                                         limits=httpx.Limits(max_connections=200)) as client:
                async def reads(token: str) -> list[httpx.Response]:
                    headers = {"Authorization": f"Bearer {token}"}
                    return [await client.get(path, headers=headers) for path in ("/users/me", "/studies")]

                async def health_probes() -> list[float]:
                    waits = []
                    async with httpx.AsyncClient(base_url=base, timeout=10) as prober:  # its own connection
                        await prober.get("/health")
                        for _ in range(8):
                            t0 = time.perf_counter()
                            assert (await prober.get("/health")).json() == {"status": "ok"}
                            waits.append(time.perf_counter() - t0)
                            await asyncio.sleep(0.03)
                    return waits

                done = await asyncio.gather(health_probes(), *(reads(t) for t in tokens * 3))
                return [r for batch in done[1:] for r in batch], done[0]

        responses, health_waits = asyncio.run(hammer())
        codes = {r.status_code for r in responses}
        assert codes <= {200, 503}, codes  # never a 500, never a hang (the client's timeout)
        refused = [r for r in responses if r.status_code == 503]
        assert refused and len(refused) < len(responses), (len(refused), len(responses))
        for response in refused:
            _assert_clear_503(response)
        # /health answers while the others are refused (its exemption itself: the test below)
        assert statistics.median(health_waits) < 0.5 and max(health_waits) < 2.0, health_waits

        # once the burst is over, everything is served again
        with httpx.Client(base_url=base, timeout=5) as client:
            after = [client.get("/users/me", headers={"Authorization": f"Bearer {t}"}) for t in tokens]
        assert all(r.status_code == 200 for r in after)


def test_health_answers_and_others_get_a_clear_503_when_places_or_connections_run_out(
        database_url: str, tmp_path: Path) -> None:
    _truncate(database_url)
    settings = make_settings(database_url, tmp_path, db_pool_size=1, db_max_overflow=0, db_pool_timeout_seconds=0.3,
                             web_max_concurrent_requests=2, web_admission_wait_seconds=1.5)
    app = create_app(settings, run_reaper=False)
    engine = sessionmaker_for(settings.sqlalchemy_url, pool_limits(settings)).kw["bind"]
    with TestClient(app) as client:
        me = {"headers": {"Authorization": f"Bearer {_participant_token(app.state.sessionmaker, 'held@example.org')}"}}
        # the app's first request builds its middleware and response models (~0.1 s idle, over 1 s on a
        # loaded CI machine): done here, so the bound below times the admission path alone
        assert client.get("/api/v1/health").status_code == 200
        # every admission place taken (as by two slow requests): /health is not admitted through the
        # limit and answers at once; a request waits its 1.5 s for a place, then 503
        held = [client.portal.call(app.state.admission.acquire) for _ in range(2)]
        t0 = time.perf_counter()
        assert client.get("/api/v1/health").json() == {"status": "ok"}
        assert time.perf_counter() - t0 < 1.0
        t0 = time.perf_counter()
        _assert_clear_503(client.get("/api/v1/users/me", **me))
        assert 1.4 < time.perf_counter() - t0 < 5
        for ticket in held:
            client.portal.call(_release, ticket)
        assert client.get("/api/v1/users/me", **me).status_code == 200

        # the only connection held outside any request: the pool timeout is a clear 503 too (for a
        # request that needs the database: /users/me of a login already checked needs none, it is cached)
        with engine.connect():
            assert client.get("/api/v1/users/me", **me).status_code == 200
            t0 = time.perf_counter()
            _assert_clear_503(client.get("/api/v1/studies", **me))
            assert time.perf_counter() - t0 < 3
        assert client.get("/api/v1/studies", **me).status_code == 200


async def _release(ticket: Ticket) -> None:
    ticket.release()


def test_recognition_that_cannot_succeed_is_refused_before_the_broker(database_url: str, tmp_path: Path) -> None:
    # A broker nobody listens on: had the request been queued, it would answer 503 (or hang), not 409/422.
    with TestClient(create_app(make_settings(database_url, tmp_path, broker_url="redis://127.0.0.1:9/0",
                                             result_backend="redis://127.0.0.1:9/0"), run_reaper=False)) as client:
        _truncate(database_url)
        token = _participant_token(client.app.state.sessionmaker, "r@example.org", Role.researcher)
        cloud = next(CLOUD.glob("*.pcd")).read_bytes()
        t0 = time.perf_counter()
        response = client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {token}"},
                               files={"cloud": ("q.pcd", cloud)})
        assert response.status_code == 409 and "no models" in response.json()["detail"], response.text
        assert time.perf_counter() - t0 < 2
        bad = client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {token}"},
                          files={"cloud": ("q.pcd", b"VERSION 0.7\nFIELDS x y z\n")})
        assert bad.status_code == 422 and bad.json()["detail"].startswith("cloud:")
        assert client.app.state.recognitions_in_flight == 0


def test_recognition_burst_beyond_the_in_flight_limit_is_refused_at_once(database_url: str, tmp_path: Path) -> None:
    # The embedded broker in tmp_path with no worker: admitted recognitions wait (up to 3 s) for nobody.
    with live_server(database_url, tmp_path, recognition_max_in_flight=2, recognition_timeout_seconds=3) as (base, app):
        token = _participant_token(app.state.sessionmaker, "burst@example.org")
        with app.state.sessionmaker() as db:  # type: ignore[attr-defined]
            db.add(ObjectModelRow(label="mug", blob_sha256="0" * 64, points=10, views=[], grasps=[], active=True))
            db.commit()
        cloud = next(CLOUD.glob("*.pcd")).read_bytes()

        async def burst() -> list[tuple[httpx.Response, float]]:
            async with httpx.AsyncClient(base_url=base, timeout=20) as client:
                async def one(delay: float) -> tuple[httpx.Response, float]:
                    await asyncio.sleep(delay)
                    t0 = time.perf_counter()
                    response = await client.post("/recognitions", headers={"Authorization": f"Bearer {token}"},
                                                 files={"cloud": ("q.pcd", cloud)})
                    return response, time.perf_counter() - t0

                # two take the process's places; six more arrive while they wait
                return await asyncio.gather(one(0), one(0), *(one(0.6) for _ in range(6)))

        answers = asyncio.run(burst())
        waited, refused = answers[:2], answers[2:]
        for response, seconds in refused:
            _assert_clear_503(response)
            assert "already waiting" in response.json()["detail"] and seconds < 1.0, seconds
        for response, seconds in waited:  # nobody answered them: a clear 503 at the timeout, not a hang
            _assert_clear_503(response)
            assert "no recognition worker answered" in response.json()["detail"] and 2.5 < seconds < 6
        assert app.state.recognitions_in_flight == 0 and app.state.replies.waiting == 0
