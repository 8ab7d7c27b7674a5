"""The load benchmark (``make bench``): hundreds of participants against a running platform, with Locust.

    .venv/bin/python -m backend.bench_load [--db embedded|postgres|both] [--shape paced|closed|recognise|all]
        [--clients 200] [--sweep 25,50,100,200] [--duration 30] [--web-workers 4]
        [--recognition-workers 2] [--plot docs/img/load-latency.png] [--json OUT]

For each database it sets up a platform of its own: a fresh data dir (and, for ``postgres``, a fresh
``crowdgrasp_bench`` database on 127.0.0.1 and Redis database 14), imports the real Kinect views of
``mosd_dev`` (``crowdgrasp dataset import``) and builds their models (``crowdgrasp models build``),
then starts the servers: ``crowdgrasp serve --no-bridge`` on the embedded default (one API process,
its worker, one more recognition worker), or ``uvicorn backend.asgi:app --workers N`` with Celery
workers on Redis. It registers every participant up front (through ``POST /auth/register``, outside
the measured window), times single recognitions, and runs the Locust users of
``backend/bench_locustfile.py``: the paced shape at each ``--sweep`` client count (the latency
against clients plot) and the closed loop at ``--clients``. Prints a table and writes the plot.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
import psutil

from crowdgrasp.shared_data import shared_dir

log = logging.getLogger("bench_load")
ROOT = Path(__file__).resolve().parents[1]
DATASET = shared_dir() / "realdata" / "mosd_dev"
PG_ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/postgres"
PG_BENCH_DB = "crowdgrasp_bench"
REDIS_BENCH_URL = "redis://127.0.0.1:6379/14"
READS = ("GET /studies", "GET /users/me", "GET /studies/{id}")
RECOGNITION = "POST /recognitions"
WATCHERS = 5
CPU_PARTS = ("api", "workers", "database", "load")


@dataclass
class RunResult:
    db: str
    shape: str
    clients: int
    window_s: float
    reads: int
    reads_per_s: float
    read_p50_ms: float
    read_p99_ms: float
    read_max_ms: float
    recognitions: int
    recognitions_per_s: float
    recognition_p50_ms: float
    recognition_p99_ms: float
    refused: int
    errors: int
    error_kinds: dict[str, int] = field(default_factory=dict)
    stream_events: int = 0
    load_1m: float = 0.0  # the machine's load average as the run ended (other work on it shows here)
    cpu_cores: dict[str, float] = field(default_factory=dict)  # cores each part used over the window


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cli(env: dict[str, str], log_to: Path, *args: str) -> None:
    with log_to.open("ab") as out:
        subprocess.run([sys.executable, "-m", "crowdgrasp.cli", *args], env=env, check=True, stdout=out, stderr=out)


def subset_dataset(source: Path, target: Path, views_per_object: int) -> Path:
    """The first ``views_per_object`` views of each object of a dataset folder, as a folder of its own
    (enough models to recognise against, without minutes of building before every run)."""
    import csv

    with (source / "manifest.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    kept: dict[str, int] = {}
    chosen = []
    for row in rows:
        if kept.get(row["label"], 0) < views_per_object:
            kept[row["label"]] = kept.get(row["label"], 0) + 1
            chosen.append(row)
    (target / "clouds").mkdir(parents=True, exist_ok=True)
    for row in chosen:
        shutil.copyfile(source / row["cloud"], target / row["cloud"])
    with (target / "manifest.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(chosen)
    return target


class Platform:
    """The servers of one benchmarked configuration, with their environment."""

    def __init__(self, db: str, data_dir: Path, web_workers: int, recognition_workers: int, dataset: Path,
                 worker_nice: int) -> None:
        self.db, self.data_dir, self.dataset, self.worker_nice = db, data_dir, dataset, worker_nice
        self.web_workers = web_workers
        self.recognition_workers = recognition_workers
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, "CROWDGRASP_DATA_DIR": str(data_dir), "CROWDGRASP_WEB_ACCESS_LOG": "false",
                    "PYTHONUNBUFFERED": "1"}
        if db == "postgres":
            url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{PG_BENCH_DB}"
            self.env.update(CROWDGRASP_DATABASE_URL=url, CROWDGRASP_BROKER_URL=REDIS_BENCH_URL,
                            CROWDGRASP_RESULT_BACKEND=REDIS_BENCH_URL)
        self.children: list[subprocess.Popen[bytes]] = []
        self.log_dir = data_dir / "logs"

    def prepare(self) -> float:
        """A fresh database with mosd_dev's views and their models; returns the build's seconds."""
        if self.data_dir.exists():
            shutil.rmtree(self.data_dir)
        self.log_dir.mkdir(parents=True)
        if self.db == "postgres":
            import psycopg
            import redis

            with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{PG_BENCH_DB}" WITH (FORCE)')
                conn.execute(f'CREATE DATABASE "{PG_BENCH_DB}"')
            redis.Redis.from_url(REDIS_BENCH_URL).flushdb()
        setup_log = self.log_dir / "setup.log"
        _cli(self.env, setup_log, "db", "upgrade")
        # the demo study and the simulated robot, as `crowdgrasp serve` seeds them (uvicorn alone does not)
        from backend.cli import seed
        from backend.core.config import Settings

        seed(Settings(data_dir=self.data_dir, database_url=self.env.get("CROWDGRASP_DATABASE_URL")),
             "ws://127.0.0.1:9")
        _cli(self.env, setup_log, "dataset", "import", str(self.dataset))
        t0 = time.perf_counter()
        _cli(self.env, setup_log, "models", "build", "--mode", "full")
        return time.perf_counter() - t0

    def _spawn(self, name: str, args: list[str]) -> None:
        out = (self.log_dir / f"{name}.log").open("wb")
        self.children.append(subprocess.Popen(args, env=self.env, stdout=out, stderr=subprocess.STDOUT,
                                              start_new_session=True))

    def start(self) -> None:
        exe = [sys.executable, "-m", "crowdgrasp.cli"]
        if self.db == "embedded":
            # the platform as a new user starts it; serve runs the API and one worker itself
            self._spawn("serve", [*exe, "serve", "--no-bridge", "--port", str(self.port),
                                  "--workers", str(self.web_workers)])
            extra = self.recognition_workers - 1
        else:
            self._spawn("uvicorn", [sys.executable, "-m", "uvicorn", "backend.asgi:app", "--host", "127.0.0.1",
                                    "--port", str(self.port), "--workers", str(self.web_workers), "--no-access-log", "--timeout-keep-alive", "75",
                                    "--log-level", "warning"])
            self._spawn("worker-builds", [*exe, "worker", "--concurrency", "1", "--queues", "builds,registration"])
            extra = self.recognition_workers
        if extra > 0:
            # below the API's priority: on a machine this small they share its cores (see docs/reliability.md)
            self._spawn("worker-recognition", [*exe, "worker", "--nice", str(self.worker_nice), "--concurrency",
                                               str(extra), "--queues", "recognition"])
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(f"{self.base}/api/v1/health?workers=true", timeout=10).json().get("workers") == "ok":
                    break
            except (httpx.TransportError, ValueError):
                pass
            if time.monotonic() > deadline or any(c.poll() is not None for c in self.children):
                raise RuntimeError(f"the platform did not start; see {self.log_dir}")
            time.sleep(0.5)

    def stop(self) -> None:
        for child in self.children:
            try:
                os.killpg(child.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for child in self.children:
            try:
                child.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
        self.children.clear()

    def log_problems(self) -> list[str]:
        """Lines of the servers' logs that speak of a failure (a 500, a pool timeout, a traceback)."""
        found = []
        for path in self.log_dir.glob("*.log"):
            for line in path.read_text(errors="replace").splitlines():
                if any(k in line for k in ("Traceback", "Exception in ASGI", "QueuePool limit", " 500 ")):
                    found.append(f"{path.name}: {line[:200]}")
        return found


async def _register(base: str, count: int, prefix: str) -> list[str]:
    """Register ``count`` participants, a few at a time, honouring Retry-After."""
    tokens: list[str] = []
    gate = asyncio.Semaphore(8)
    async with httpx.AsyncClient(base_url=f"{base}/api/v1", timeout=30) as client:
        async def one(i: int) -> None:
            async with gate:
                for _ in range(20):
                    response = await client.post("/auth/register", json={
                        "email": f"{prefix}-{i}@bench.example.org", "password": f"bench-password-{i}"})
                    if response.status_code == 201:
                        tokens.append(response.json()["access_token"])
                        return
                    if response.status_code != 503:
                        raise RuntimeError(f"registration {i}: {response.status_code} {response.text}")
                    await asyncio.sleep(float(response.headers.get("Retry-After", "1")))
                raise RuntimeError(f"registration {i}: still refused after 20 tries")

        await asyncio.gather(*(one(i) for i in range(count)))
    return tokens


def _single_recognitions(base: str, token: str, clouds: list[Path], count: int = 12) -> dict[str, float]:
    """Recognitions one after another on an idle platform: the worker's own time and the request's."""
    worker_ms, request_ms = [], []
    with httpx.Client(base_url=f"{base}/api/v1", timeout=60, headers={"Authorization": f"Bearer {token}"}) as client:
        for i in range(count):
            path = clouds[i % len(clouds)]
            t0 = time.perf_counter()
            response = client.post("/recognitions", files={"cloud": (path.name, path.read_bytes())})
            elapsed = 1000 * (time.perf_counter() - t0)
            if response.status_code != 200:
                raise RuntimeError(f"single recognition: {response.status_code} {response.text}")
            if i >= 2:  # the first ones load the models into each worker
                worker_ms.append(float(response.json()["ms"]))
                request_ms.append(elapsed)
    return {"worker_ms_p50": statistics.median(worker_ms), "request_ms_p50": statistics.median(request_ms)}


def _study_id(base: str, token: str) -> int:
    studies = httpx.get(f"{base}/api/v1/studies", headers={"Authorization": f"Bearer {token}"}, timeout=30).json()
    items = studies["items"] if isinstance(studies, dict) else studies
    return int(next(s["id"] for s in items if s.get("on_the_fly_allowed", True)))


def _part_of(process: psutil.Process, platform_pids: set[int], locust_pid: int) -> str | None:
    """Which part of the benchmark a process is: api, workers, database, load (Locust), other."""
    try:
        name, cmdline = process.name(), " ".join(process.cmdline())
        lineage = {process.pid, *(p.pid for p in process.parents())}
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return None
    if locust_pid in lineage:
        return "load"
    if lineage & platform_pids:
        return "workers" if ("celery" in cmdline or " worker" in cmdline) else "api"
    if name.startswith(("postgres", "redis-server")):
        return "database"
    return "other"


def _cpu_by_part(platform_pids: set[int], locust_pid: int) -> dict[str, float]:
    totals: dict[str, float] = {}
    for process in psutil.process_iter():
        part = _part_of(process, platform_pids, locust_pid)
        if part is None:
            continue
        try:
            times = process.cpu_times()
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
        totals[f"{part}:{process.pid}"] = times.user + times.system + times.children_user + times.children_system
    return totals


def _cores_used(before: dict[str, float], after: dict[str, float], seconds: float) -> dict[str, float]:
    """Cores each part used between two snapshots (a process that ended meanwhile counts up to its end)."""
    used: dict[str, float] = {}
    for key in set(before) | set(after):
        part = key.split(":")[0]
        used[part] = used.get(part, 0.0) + max(0.0, after.get(key, before.get(key, 0.0)) - before.get(key, 0.0))
    return {part: round(cpu / seconds, 2) for part, cpu in sorted(used.items())}


def run_locust(platform: Platform, shape: str, clients: int, duration_s: int, work: Path,
               tokens: Path, watcher_tokens: Path, study_id: int) -> RunResult:
    out = work / f"locust-{platform.db}-{shape}-{clients}.json"
    env = {**os.environ, "BENCH_SHAPE": shape, "BENCH_TOKENS": str(tokens), "BENCH_WATCHER_TOKENS": str(watcher_tokens),
           "BENCH_STUDY_ID": str(study_id), "BENCH_CLOUDS": str(DATASET / "clouds"), "BENCH_OUT": str(out),
           "BENCH_WATCHERS": str(WATCHERS)}
    users = clients + (0 if shape == "recognise" else WATCHERS)
    classes = ["Recogniser"] if shape == "recognise" else ["Participant", "QueueWatcher"]
    locust = subprocess.Popen([sys.executable, "-m", "locust", "-f", str(ROOT / "backend" / "bench_locustfile.py"),
                               "--headless", "--host", platform.base, "-u", str(users), "-r", str(max(users, 50)),
                               "-t", f"{duration_s}s", "--stop-timeout", "15", "--only-summary", "--loglevel", "WARNING",
                               *classes],
                              env=env, stdout=subprocess.DEVNULL, stderr=(work / "locust.log").open("ab"), cwd=work)
    platform_pids = {child.pid for child in platform.children}
    time.sleep(min(3.0, duration_s / 4))  # past the spawn: the snapshots bracket the measured window
    cpu_before, t_before = _cpu_by_part(platform_pids, locust.pid), time.monotonic()
    time.sleep(max(1.0, duration_s - 2 * min(3.0, duration_s / 4)))
    cores = _cores_used(cpu_before, _cpu_by_part(platform_pids, locust.pid), time.monotonic() - t_before)
    locust.wait()
    doc = json.loads(out.read_text())
    # the measured window: from every user started to the run's end (not the stop's wait for users)
    window = float(min(doc["window_s"], duration_s - doc["spawn_s"]))
    records = [(str(r[0]), float(r[1]), str(r[2])) for r in doc["records"] if r[3] <= window]
    reads = [ms for name, ms, outcome in records if name in READS and outcome == "ok"]
    recognitions = [ms for name, ms, outcome in records if name == RECOGNITION and outcome == "ok"]
    refused = sum(1 for name, _, outcome in records if name == RECOGNITION and outcome == "refused")
    kinds: dict[str, int] = {}
    for name, _, outcome in records:
        if outcome not in ("ok", "refused") or (outcome == "refused" and name != RECOGNITION):
            key = f"{name}: {outcome}"
            kinds[key] = kinds.get(key, 0) + 1
    return RunResult(platform.db, shape, clients, round(window, 1), len(reads), round(len(reads) / window, 1),
                     round(_pct(reads, 0.5), 1), round(_pct(reads, 0.99), 1), round(max(reads, default=0), 1),
                     len(recognitions), round(len(recognitions) / window, 2), round(_pct(recognitions, 0.5), 1),
                     round(_pct(recognitions, 0.99), 1), refused, sum(kinds.values()), kinds,
                     int(doc.get("stream_events", 0)), os.getloadavg()[0], cores)


@contextmanager
def running(platform: Platform) -> Iterator[Platform]:
    platform.start()
    try:
        yield platform
    finally:
        platform.stop()


def bench_database(db: str, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    dataset = work / "dataset"
    if not (dataset / "manifest.csv").exists():
        subset_dataset(DATASET, dataset, args.views_per_object)
    web_workers = args.web_workers if db == "postgres" else args.embedded_web_workers
    platform = Platform(db, work / f"data-{db}", web_workers, args.recognition_workers, dataset, args.worker_nice)
    log.info("%s: importing %d views per object of mosd_dev and building their models", db, args.views_per_object)
    build_s = platform.prepare()
    results: list[RunResult] = []
    with running(platform):
        clients_needed = max([args.clients, *args.sweep])
        t0 = time.perf_counter()
        tokens = asyncio.run(_register(platform.base, clients_needed, f"p-{db}"))
        watchers = asyncio.run(_register(platform.base, WATCHERS, f"w-{db}"))
        register_s = time.perf_counter() - t0
        tokens_file, watchers_file = work / f"tokens-{db}.json", work / f"watchers-{db}.json"
        tokens_file.write_text(json.dumps(tokens))
        watchers_file.write_text(json.dumps(watchers))
        study_id = _study_id(platform.base, tokens[0])
        single = _single_recognitions(platform.base, tokens[0], sorted((DATASET / "clouds").glob("*.pcd")))
        log.info("%s: %d participants registered in %.1f s; one recognition: %s", db, len(tokens), register_s, single)
        plan = ([("paced", n) for n in args.sweep] if "paced" in args.shapes else [])
        plan += ([("closed", args.clients)] if "closed" in args.shapes else [])
        # enough recognisers to keep every worker busy, within what the API processes wait on at once
        plan += ([("recognise", 2 * platform.recognition_workers)] if "recognise" in args.shapes else [])
        for shape, clients in plan:
            result = run_locust(platform, shape, clients, args.duration, work, tokens_file, watchers_file, study_id)
            log.info("%s", _row(result))
            results.append(result)
        after = httpx.get(f"{platform.base}/api/v1/health", timeout=5)
        health_after_ms = after.elapsed.total_seconds() * 1000
    return {"db": db, "build_s": round(build_s, 1), "register_s": round(register_s, 1), "single_recognition": single,
            "web_processes": platform.web_workers, "recognition_workers": platform.recognition_workers,
            "health_after_ms": round(health_after_ms, 1), "log_problems": platform.log_problems()[:20],
            "runs": [asdict(r) for r in results]}


HEADER = ("| db | shape | clients | reads/s | read p50 / p99 (ms) | recognitions/s | recognition p50 / p99 (ms) "
          "| refused (503) | errors | load avg | cores: API / workers / db / Locust |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")


def _row(r: RunResult) -> str:
    return (f"| {r.db} | {r.shape} | {r.clients} | {r.reads_per_s:.0f} | {r.read_p50_ms:.0f} / {r.read_p99_ms:.0f} "
            f"| {r.recognitions_per_s:.1f} | {r.recognition_p50_ms:.0f} / {r.recognition_p99_ms:.0f} | {r.refused} "
            f"| {r.errors} | {r.load_1m:.1f} | {' / '.join(f'{r.cpu_cores.get(k, 0):.2f}' for k in CPU_PARTS)} |")


def plot(report: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for doc, colour in zip(report, ("tab:blue", "tab:orange")):
        paced = sorted((r for r in doc["runs"] if r["shape"] == "paced"), key=lambda r: r["clients"])
        if not paced:
            continue
        label = (f"embedded (SQLite, {doc['web_processes']} process{'es' if doc['web_processes'] > 1 else ''})"
                 if doc["db"] == "embedded" else f"PostgreSQL + Redis ({doc['web_processes']} processes)")
        xs = [r["clients"] for r in paced]
        ax.plot(xs, [r["read_p99_ms"] for r in paced], "o-", color=colour, label=f"{label}: p99")
        ax.plot(xs, [r["read_p50_ms"] for r in paced], "s--", color=colour, alpha=0.7, label=f"{label}: p50")
    ax.axhline(250, color="grey", linestyle=":", linewidth=1)
    ax.text(ax.get_xlim()[0], 255, " target p99 ≤ 250 ms (embedded)", color="grey", fontsize=8, va="bottom")
    ax.set_xlabel("concurrent participants (each one request a second)")
    ax.set_ylabel("read latency (ms)")
    ax.set_title("CrowdGrasp API: read latency against clients (paced load)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", choices=["embedded", "postgres", "both"], default="both")
    parser.add_argument("--shape", choices=["paced", "closed", "recognise", "all"], default="all",
                        help="paced and closed: participants browsing and recognising; recognise: recognitions only.")
    parser.add_argument("--clients", type=int, default=200, help="Participants of the closed-loop run.")
    parser.add_argument("--sweep", default="25,50,100,200", help="Participant counts of the paced runs.")
    parser.add_argument("--duration", type=int, default=30, help="Seconds each run is measured.")
    parser.add_argument("--web-workers", type=int, default=4, help="Uvicorn processes on PostgreSQL.")
    parser.add_argument("--embedded-web-workers", type=int, default=1,
                        help="Uvicorn processes of crowdgrasp serve on the embedded default (its default: 1).")
    parser.add_argument("--recognition-workers", type=int, default=2, help="Worker processes serving recognitions.")
    parser.add_argument("--worker-nice", type=int, default=10, help="Niceness of the extra recognition workers.")
    parser.add_argument("--views-per-object", type=int, default=4, help="Views of each mosd_dev object to build from.")
    parser.add_argument("--plot", type=Path, default=None, help="Write the latency-against-clients PNG here.")
    parser.add_argument("--json", type=Path, default=None, help="Write every figure as JSON here.")
    parser.add_argument("--work-dir", type=Path, default=None, help="Keep data, logs and Locust output here.")
    args = parser.parse_args(argv)
    args.shapes = {"paced", "closed", "recognise"} if args.shape == "all" else {args.shape}
    args.sweep = [int(n) for n in args.sweep.split(",") if n] if "paced" in args.shapes else []
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="crowdgrasp-load-"))
    work.mkdir(parents=True, exist_ok=True)
    report = [bench_database(db, args, work) for db in (["embedded", "postgres"] if args.db == "both" else [args.db])]
    print(f"\nLoad benchmark ({os.cpu_count()} cores; work dir {work})\n")
    print(HEADER)
    for doc in report:
        for r in doc["runs"]:
            print(_row(RunResult(**r)))
    for doc in report:
        single = doc["single_recognition"]
        print(f"\n{doc['db']}: build {doc['build_s']} s; {doc['web_processes']} API process(es), "
              f"{doc['recognition_workers']} recognition workers; one recognition {single['worker_ms_p50']:.0f} ms on "
              f"the worker ({single['request_ms_p50']:.0f} ms end to end), so at most "
              f"{1000 * doc['recognition_workers'] / single['worker_ms_p50']:.1f}/s; /health after the load "
              f"{doc['health_after_ms']} ms")
        for r in doc["runs"]:
            if r["shape"] == "recognise":
                ideal = 1000 * doc["recognition_workers"] / single["worker_ms_p50"]
                print(f"  recognitions only, {r['clients']} clients: {r['recognitions_per_s']:.1f}/s, "
                      f"{100 * r['recognitions_per_s'] / ideal:.0f}% of workers / single time")
        for r in doc["runs"]:
            if r["error_kinds"]:
                print(f"  {r['shape']} {r['clients']}: {r['error_kinds']}")
        for line in doc["log_problems"]:
            print(f"  log: {line}")
    if args.plot:
        plot(report, args.plot)
        print(f"\nplot: {args.plot}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
