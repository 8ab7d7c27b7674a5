"""Hostile uploads against ordinary reads (``make bench``): issue 19's PLY and PCD files, 20 at once, through
the public REST interface of a real server (uvicorn in its own process, loopback, a fresh SQLite platform).

    .venv/bin/python -m backend.bench_hostile [--seconds 10] [--rounds 2] [--readers 4] [--burst 20] [--every 1.0]

Prints the p50 / p99 of ``GET /api/v1/studies`` read back to back by ``--readers`` clients in three
phases, alternated ``--rounds`` times: alone; while bursts of ``--burst`` ordinary recognition uploads
(a real 13,704-point view, read and checked whole, then 409: no models) arrive at once every ``--every``
seconds; and while bursts of hostile ones do (a guest's: half the 377-byte PLY declaring two million
faces, half the 1.1 MB PCD claiming 100 MB). Then the uploads' own answer times and status codes. The
uploads come from a process of their own, so that sending them does not slow the readers' client.
Exits 1 unless every hostile upload answered 422, every ordinary one 409, and no file was left behind.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from datetime import timedelta
from pathlib import Path

import httpx

from backend.core.config import Settings
from backend.core.db import session_scope, utcnow
from backend.core.migrate import upgrade
from backend.models import Role
from backend.services import accounts
from crowdgrasp.shared_data import shared_dir

log = logging.getLogger("bench_hostile")
ROOT = Path(__file__).resolve().parents[1]
MILK = shared_dir() / "realdata" / "milk_color.pcd"
ADMIN = ("admin@bench.local", "bench-password")
STUDIES = 5
#: Every hostile upload is refused by the reader, never turned away for capacity or the guest volume:
#: the benchmark measures what parsing them costs the reads, not what the limits in front of it save.
SERVER_ENV = {"CROWDGRASP_RECOGNITION_MAX_IN_FLIGHT": "64", "CROWDGRASP_GUEST_UPLOAD_MAX_BYTES": str(1 << 40),
              "CROWDGRASP_WEB_ACCESS_LOG": "false", "CROWDGRASP_PASSWORD_HASH_TIME_COST": "1",
              "CROWDGRASP_PASSWORD_HASH_MEMORY_KIB": "64"}


def hostile_files() -> list[tuple[str, bytes]]:
    """Issue 19's files: the PLY whose faces (lists, first length -1) come before the vertices, and the PCD bomb."""
    header = (b"ply\nformat binary_little_endian 1.0\nelement face 2000000\nproperty list char char vertex_indices\n"
              b"element vertex 10\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    ply = header + b"\xff" + bytes(377 - len(header) - 1)
    points = 6_250_000
    pcd_header = (f"VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH {points}\nHEIGHT 1\n"
                  f"POINTS {points}\nDATA binary_compressed\n").encode()
    usize = points * 16
    stream = b"\x00\x00" + bytes([7 << 5, 255, 0]) * ((usize - 1) // 264)
    pcd = pcd_header + struct.pack("<II", len(stream), usize) + stream
    return [("faces.ply", ply), ("bomb.pcd", pcd)]


def ordinary_files() -> list[tuple[str, bytes]]:
    """A real Kinect view (13,704 points, PCL's binary_compressed): read and checked whole, then refused 409
    (this platform has no models), which is what a recognition costs the API before its worker."""
    return [("milk.pcd", MILK.read_bytes())]


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] if ordered else float("nan")


def summary(samples: list[float]) -> str:
    if not samples:
        return "no samples"
    return (f"p50 {1000 * statistics.median(samples):7.1f} ms   p99 {1000 * percentile(samples, 0.99):7.1f} ms   "
            f"max {1000 * max(samples):7.1f} ms   n={len(samples)}")


def _port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_server(data_dir: Path, port: int) -> subprocess.Popen[bytes]:
    env = {**os.environ, "CROWDGRASP_DATA_DIR": str(data_dir), **SERVER_ENV}
    server = subprocess.Popen([sys.executable, "-m", "uvicorn", "backend.asgi:app", "--host", "127.0.0.1", "--port",
                               str(port), "--log-level", "warning", "--no-access-log"], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=(data_dir / "server.log").open("wb"))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=1).status_code == 200:
                return server
        except httpx.HTTPError:
            pass
        if server.poll() is not None:
            break
        time.sleep(0.2)
    server.kill()
    raise SystemExit(f"the server did not start; see {data_dir / 'server.log'}")


def seed(base: str) -> tuple[str, str]:
    """Studies to list (created by an admin through REST) and a guest token for the reads and uploads."""
    with httpx.Client(base_url=base, timeout=30) as http:
        token = http.post("/auth/login", json={"email": ADMIN[0], "password": ADMIN[1]}).json()["access_token"]
        now = utcnow()
        for i in range(STUDIES):
            http.post("/studies", headers={"Authorization": f"Bearer {token}"}, json={
                "name": f"bench {i}", "start_date": (now - timedelta(days=1)).isoformat(),
                "end_date": (now + timedelta(days=30)).isoformat(), "session_minutes": 10}).raise_for_status()
        reader = http.post("/auth/guest").json()["access_token"]
        attacker = http.post("/auth/guest").json()["access_token"]
    return reader, attacker


async def read_loop(client: httpx.AsyncClient, token: str, until: float, samples: list[float]) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    while time.perf_counter() < until:
        t0 = time.perf_counter()
        response = await client.get("/studies", headers=headers)
        samples.append(time.perf_counter() - t0)
        response.raise_for_status()


async def upload_loop(client: httpx.AsyncClient, token: str, until: float, args: argparse.Namespace,
                      times: list[float], statuses: Counter[int]) -> None:
    """Bursts of ``args.burst`` uploads at once, one burst every ``args.every`` seconds."""
    files = hostile_files() if args.kind == "hostile" else ordinary_files()
    burst, every = args.burst, args.every
    headers = {"Authorization": f"Bearer {token}"}

    async def one(i: int) -> None:
        name, data = files[i % len(files)]
        t0 = time.perf_counter()
        response = await client.post("/recognitions", headers=headers, files={"cloud": (name, data)})
        times.append(time.perf_counter() - t0)
        statuses[response.status_code] += 1

    while time.perf_counter() < until:
        started = time.perf_counter()
        await asyncio.gather(*(one(i) for i in range(burst)))
        await asyncio.sleep(max(0.0, every - (time.perf_counter() - started)))


async def read_phase(base: str, reader: str, args: argparse.Namespace) -> list[float]:
    reads: list[float] = []
    async with httpx.AsyncClient(base_url=base, timeout=60, limits=httpx.Limits(max_connections=args.readers + 2)) as client:
        until = time.perf_counter() + args.seconds
        await asyncio.gather(*(read_loop(client, reader, until, reads) for _ in range(args.readers)))
    return reads


async def attack(base: str, attacker: str, args: argparse.Namespace) -> tuple[list[float], Counter[int]]:
    times: list[float] = []
    statuses: Counter[int] = Counter()
    async with httpx.AsyncClient(base_url=base, timeout=60, limits=httpx.Limits(max_connections=args.burst + 2)) as client:
        await upload_loop(client, attacker, time.perf_counter() + args.seconds, args, times, statuses)
    return times, statuses


def start_uploads(base: str, token: str, args: argparse.Namespace, kind: str) -> subprocess.Popen[str]:
    """The uploads from a process of their own, so that sending them costs the readers' client nothing."""
    return subprocess.Popen([sys.executable, "-m", "backend.bench_hostile", "--attack", base, token, "--kind", kind,
                             "--seconds", str(args.seconds), "--burst", str(args.burst), "--every", str(args.every)],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)


def reads_under(base: str, reader: str, uploader: str, args: argparse.Namespace, kind: str,
                into: dict[str, list[float]], statuses: dict[str, Counter[int]]) -> None:
    """One phase: the reads while ``kind`` uploads arrive in bursts; their times and answers collected."""
    uploading = start_uploads(base, uploader, args, kind)
    into[f"reads+{kind}"] += asyncio.run(read_phase(base, reader, args))
    out, _ = uploading.communicate(timeout=args.seconds + 120)
    result = json.loads(out)
    into[kind] += result["times"]
    statuses[kind].update({int(k): v for k, v in result["statuses"].items()})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each phase")
    parser.add_argument("--rounds", type=int, default=2, help="times the three phases are run, alternated")
    parser.add_argument("--readers", type=int, default=4, help="clients reading GET /studies back to back")
    parser.add_argument("--burst", type=int, default=20, help="uploads sent at once")
    parser.add_argument("--every", type=float, default=1.0, help="seconds between bursts")
    parser.add_argument("--attack", nargs=2, metavar=("BASE", "TOKEN"), help=argparse.SUPPRESS)
    parser.add_argument("--kind", choices=["hostile", "ordinary"], default="hostile", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.attack:  # an uploading process of its own (see start_uploads)
        times, answers = asyncio.run(attack(args.attack[0], args.attack[1], args))
        print(json.dumps({"times": times, "statuses": answers}))
        return 0
    data_dir = Path(tempfile.mkdtemp(prefix="crowdgrasp-bench-hostile-"))
    settings = Settings(data_dir=data_dir)
    upgrade(settings.sqlalchemy_url)
    with session_scope(settings.sqlalchemy_url) as db:
        accounts.create_user(db, ADMIN[0], ADMIN[1], Role.admin)
    port = _port()
    server = start_server(data_dir, port)
    base = f"http://127.0.0.1:{port}/api/v1"
    samples: dict[str, list[float]] = {k: [] for k in ("reads", "reads+ordinary", "reads+hostile", "ordinary", "hostile")}
    statuses: dict[str, Counter[int]] = {"ordinary": Counter(), "hostile": Counter()}
    try:
        reader, uploader = seed(base)
        asyncio.run(read_phase(base, reader, argparse.Namespace(**{**vars(args), "seconds": 2.0})))  # warm-up
        for _ in range(args.rounds):  # alternated, so that other work on the machine weighs on each alike
            samples["reads"] += asyncio.run(read_phase(base, reader, args))
            reads_under(base, reader, uploader, args, "ordinary", samples, statuses)
            reads_under(base, reader, uploader, args, "hostile", samples, statuses)
    finally:
        server.terminate()
        server.wait(timeout=30)
    left = sorted(p for p in settings.blob_root.rglob("*") if p.is_file()) if settings.blob_root.exists() else []
    rows = [("reads alone", samples["reads"]),
            (f"reads, {args.burst} ordinary uploads at once every {args.every:.1f} s", samples["reads+ordinary"]),
            (f"reads, {args.burst} hostile uploads at once every {args.every:.1f} s", samples["reads+hostile"]),
            ("the ordinary uploads (milk_color.pcd: 409)", samples["ordinary"]),
            ("the hostile uploads (issue 19's PLY, PCD: 422)", samples["hostile"])]
    print(f"Hostile uploads vs reads: uvicorn (1 process, SQLite) on loopback, {args.readers} clients reading "
          f"GET /api/v1/studies ({STUDIES} studies) back to back, {args.rounds} × {args.seconds:.0f} s per phase")
    width = max(len(label) for label, _ in rows)
    for label, values in rows:
        print(f"  {label:<{width}}  {summary(values)}")
    print(f"  answers: ordinary {dict(sorted(statuses['ordinary'].items()))}, hostile "
          f"{dict(sorted(statuses['hostile'].items()))}; files left in the blob store: {len(left)}")
    return 0 if set(statuses["hostile"]) == {422} and set(statuses["ordinary"]) == {409} and not left else 1


if __name__ == "__main__":
    sys.exit(main())
