"""Backend benchmark (``make bench``): latency of the calls participants, researchers and bridges make
most, against a real server (uvicorn, loopback) on a fresh database.

    .venv/bin/python -m backend.bench [--database-url URL] [--requests N]

Prints p50 / p95 per call and requests per second, one client at a time and with concurrent clients.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta
from pathlib import Path

import httpx
import uvicorn

from backend.core.config import Settings
from backend.core.db import session_scope, utcnow
from backend.core.migrate import upgrade
from backend.main import create_app
from backend.models import Appointment, AppointmentStatus, Role, Slot
from backend.services import accounts
from crowdgrasp.shared_data import shared_dir

MILK = shared_dir() / "realdata" / "milk_color.pcd"


def _port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _stats(samples: list[float]) -> str:
    ordered = sorted(samples)
    p95 = ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))]
    return f"p50 {1000 * statistics.median(ordered):7.1f} ms   p95 {1000 * p95:7.1f} ms   n={len(ordered)}"


def _time(call: Callable[[int], object], n: int) -> list[float]:
    samples = []
    for i in range(n):
        t0 = time.perf_counter()
        call(i)
        samples.append(time.perf_counter() - t0)
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--database-url", default=None, help="default: SQLite in a temporary data folder")
    parser.add_argument("--requests", type=int, default=200)
    args = parser.parse_args()
    data_dir = Path(tempfile.mkdtemp(prefix="crowdgrasp-bench-"))
    settings = Settings(data_dir=data_dir, database_url=args.database_url, login_max_attempts_per_ip=10**6,
                        login_max_failures_per_account=10**6)
    upgrade(settings.sqlalchemy_url)
    with session_scope(settings.sqlalchemy_url) as db:
        accounts.create_user(db, "admin@bench.local", "bench-password", Role.admin)
    port = _port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    threading.Thread(target=server.run, daemon=True).start()
    while not server.started:
        time.sleep(0.05)
    base = f"http://127.0.0.1:{port}/api/v1"
    http = httpx.Client(base_url=base, timeout=30)
    n = args.requests
    print(f"CrowdGrasp backend on {settings.sqlalchemy_url.split(':')[0]}, one client, {n} requests per call")

    login = lambda i: http.post("/auth/login", json={"email": "admin@bench.local", "password": "bench-password"})  # noqa: E731
    print(f"  POST /auth/login (argon2id)       {_stats(_time(login, max(20, n // 10)))}")
    token = login(0).json()["access_token"]
    auth = {"Authorization": f"Bearer {token}"}
    http.headers.update(auth)
    print(f"  GET  /users/me                    {_stats(_time(lambda i: http.get('/users/me'), n))}")
    robot = http.post("/robots", json={"name": "bench", "kind": "sim", "bridge_url": "ws://127.0.0.1:1"}).json()
    now = utcnow()
    study = http.post("/studies", json={"name": "bench", "start_date": (now - timedelta(days=1)).isoformat(),
                                        "end_date": (now + timedelta(days=400)).isoformat(), "session_minutes": 10,
                                        "parallel_allowed": True}).json()
    condition = http.post(f"/studies/{study['id']}/conditions", json={"name": "c", "robot_id": robot["id"]}).json()
    slots = http.post(f"/studies/{study['id']}/slots", json={"condition_id": condition["id"], "series": {
        "first_start": (now + timedelta(hours=1)).isoformat(), "count": 400, "gap_minutes": 0}}).json()
    slots_path = f"/studies/{study['id']}/slots"
    print(f"  GET  /studies/{{id}}/slots (400)    {_stats(_time(lambda i: http.get(slots_path), n // 4))}")
    participants = []
    for i in range(n // 4):
        r = httpx.post(f"{base}/auth/register", json={"email": f"p{i}@example.org", "password": "participant-pw"})
        participants.append(r.json()["access_token"])
    book = lambda i: http.post(f"/slots/{slots[i]['id']}/book", headers={"Authorization": f"Bearer {participants[i]}"})  # noqa: E731
    print(f"  POST /slots/{{id}}/book             {_stats(_time(book, len(participants)))}")

    # a live session on the robot, so grasp uploads have somewhere to go
    me = http.get("/users/me").json()
    with session_scope(settings.sqlalchemy_url) as db:
        slot = Slot(condition_id=condition["id"], study_id=study["id"], robot_id=robot["id"],
                    start=now - timedelta(minutes=1), end=now + timedelta(minutes=9))
        db.add(slot)
        db.flush()
        appointment = Appointment(slot_id=slot.id, study_id=study["id"], user_id=me["id"],
                                  status=AppointmentStatus.booked, slot_claim=slot.id)
        db.add(appointment)
        db.flush()
        appointment_id = appointment.id
    http.post(f"/appointments/{appointment_id}/begin")
    cloud = MILK.read_bytes()
    meta = {"captured_at": utcnow().isoformat(), "gripper_pose": {"position": [0.6, 0, 0.8], "orientation": [0, 0, 0, 1]}}

    def upload(i: int) -> None:
        meta["captured_at"] = utcnow().isoformat()
        r = httpx.post(f"{base}/grasps", headers={"Authorization": f"Bearer {robot['token']}", "Idempotency-Key": f"k{i}"},
                       files={"cloud": ("milk.pcd", cloud)}, data={"metadata": json.dumps(meta)}, timeout=30)
        assert r.status_code == 201, r.text

    uploads = max(20, n // 10)
    print(f"  POST /grasps (13,704-point PCD)   {_stats(_time(upload, uploads))}")
    grasp_id = http.get("/grasps?limit=1").json()["items"][0]["id"]
    cloud_path = f"/grasps/{grasp_id}/cloud.pcd"
    print(f"  GET  /grasps/{{id}}/cloud.pcd       {_stats(_time(lambda i: http.get(cloud_path), n // 2))}")

    shared = httpx.Client(base_url=base, headers=auth, timeout=30, limits=httpx.Limits(max_connections=32))
    for clients in (4, 16):
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=clients) as pool:
            list(pool.map(lambda i: shared.get("/users/me"), range(n * 2)))
        print(f"  GET  /users/me, {clients:2d} concurrent     {2 * n / (time.perf_counter() - start):7.0f} requests/s")
    server.should_exit = True


if __name__ == "__main__":
    main()
