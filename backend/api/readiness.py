"""Readiness: whether the database, the broker, the workers and every robot's bridge answer now.

``GET /health?deep=true`` runs every check at once, each under its own short timeout, so the probe
answers within a few seconds whatever is down. The checks use connections of their own (the
database through an unpooled engine, Redis through a fresh client), never the API's pool, so a
probe neither waits behind requests nor takes a connection one of them needs. Answers never carry
a URL's password: every detail is scrubbed of the configured credentials.
"""

from __future__ import annotations

import asyncio
import logging
import sqlite3
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from datetime import datetime
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, TypeVar

import anyio
from pydantic import BaseModel, Field
from sqlalchemy import Engine, create_engine, inspect, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, SQLAlchemyError
from sqlalchemy.pool import NullPool

from backend.api.routes.robots import probe_bridge
from backend.core.celery_app import QUEUE_BUILDS, QUEUE_RECOGNITION, QUEUE_REGISTRATION
from backend.core.config import Settings
from backend.core.db import utcnow
from backend.models import Robot

log = logging.getLogger(__name__)

#: Each check's own limit; the whole probe takes about the longest of them (they run concurrently).
DATABASE_TIMEOUT_S = 2.0
BROKER_TIMEOUT_S = 2.0
WORKERS_TIMEOUT_S = 3.0
# only a hung broker meets this one: the ping gives up at WORKERS_TIMEOUT_S first, saying which queues were silent
WORKERS_OUTER_TIMEOUT_S = WORKERS_TIMEOUT_S + 2.0
BRIDGE_TIMEOUT_S = 1.0
#: A bridge posts a heartbeat every 5 s; this many seconds without one means it cannot reach the API.
HEARTBEAT_STALE_S = 30.0

QUEUES = (QUEUE_BUILDS, QUEUE_REGISTRATION, QUEUE_RECOGNITION)

# A check stuck in a thread (a database host that drops packets) is abandoned at its timeout; the
# limiter caps how many such threads can pile up when probes keep coming.
_CHECK_THREADS = anyio.CapacityLimiter(4)

T = TypeVar("T")


class HealthOut(BaseModel):
    """The liveness answer (without deep=true)."""

    status: Literal["ok"]
    workers: Literal["ok", "unreachable"] | None = Field(None, description="Present with workers=true.")
    answered_by: dict[str, Any] | None = Field(None, description="The worker that answered (host name, pid).")


class ReadyOut(BaseModel):
    """The readiness answer (deep=true) to anyone but researchers and admins: the outcome only."""

    status: Literal["ready", "not ready"]


class CheckOut(BaseModel):
    ok: bool
    latency_ms: float = Field(description="How long the check took, in milliseconds.")
    detail: str = Field("", description="What was found, or why the check failed.")


class BrokerCheckOut(CheckOut):
    queues: dict[str, int] | None = Field(None, description="Messages waiting per Celery queue, when the broker tells.")


class WorkersCheckOut(CheckOut):
    queues: dict[str, bool] | None = Field(None, description="Per Celery queue, whether a worker answered on it.")


class DatabaseCheckOut(CheckOut):
    revision: str | None = Field(None, description="The database's migration revision.")


class RobotCheckOut(CheckOut):
    robot_id: int
    name: str
    heartbeat_age_seconds: float | None = Field(description="Seconds since the bridge's last heartbeat; null: never.")


class ReadinessOut(BaseModel):
    """Every check's outcome; `failed` names those that failed (empty when ready)."""

    status: Literal["ready", "not ready"]
    detail: str = Field(description="'ready', or which checks failed and why.")
    checked_at: datetime
    database: DatabaseCheckOut
    broker: BrokerCheckOut
    workers: WorkersCheckOut | None = Field(None, description="Present with workers=true.")
    robots: list[RobotCheckOut] | None = Field(None, description="Present unless robots=false.")
    failed: list[str]


@dataclass
class _Timed:
    ok: bool
    detail: str
    latency_ms: float
    extra: Any = None


async def _timed(check: Callable[[], Awaitable[tuple[bool, str, Any]]], timeout_s: float, what: str) -> _Timed:
    started = time.perf_counter()
    try:
        with anyio.fail_after(timeout_s):
            ok, detail, extra = await check()
    except TimeoutError:
        ok, detail, extra = False, f"{what} did not answer within {timeout_s:g} s", None
    except Exception as exc:  # whatever the failure, the probe reports it rather than answering 500
        ok, detail, extra = False, f"{what}: {type(exc).__name__}: {exc}", None
    return _Timed(ok, detail, round((time.perf_counter() - started) * 1000, 1), extra)


async def _in_thread(function: Callable[[], T]) -> T:
    return await anyio.to_thread.run_sync(function, abandon_on_cancel=True, limiter=_CHECK_THREADS)


# --- database -----------------------------------------------------------------------------------

@lru_cache
def _probe_engine(url: str) -> Engine:
    """An unpooled engine: every probe opens a connection of its own, so it measures reachability."""
    if url.startswith("sqlite"):
        return create_engine(url, poolclass=NullPool, connect_args={"timeout": DATABASE_TIMEOUT_S})
    connect_args = {"connect_timeout": max(1, int(DATABASE_TIMEOUT_S))} if "psycopg" in url or url.startswith(
        "postgresql") else {}
    return create_engine(url, poolclass=NullPool, connect_args=connect_args)


@lru_cache
def _code_heads() -> frozenset[str]:
    from alembic.script import ScriptDirectory

    from backend.core.migrate import alembic_config

    return frozenset(ScriptDirectory.from_config(alembic_config("sqlite://")).get_heads())


def _database_rows(url: str) -> tuple[bool, str, Any]:
    if url.startswith("sqlite"):
        database = make_url(url).database
        if database and database != ":memory:" and not Path(database).is_file():  # connecting would create it
            return False, f"the SQLite database {Path(database).name} does not exist: run `crowdgrasp db upgrade`", None
    engine = _probe_engine(url)
    with engine.connect() as conn:
        if engine.dialect.name == "postgresql":
            # a migration holding alembic_version's lock must not hold the probe
            conn.execute(text(f"SET statement_timeout = {int(DATABASE_TIMEOUT_S * 1000)}"))
            conn.commit()
        conn.execute(text("SELECT 1"))
        try:
            revisions = set(conn.scalars(text("SELECT version_num FROM alembic_version")))
            robots = [tuple(row) for row in conn.execute(
                select(Robot.id, Robot.name, Robot.bridge_url, Robot.last_heartbeat_at).order_by(Robot.id))]
        except SQLAlchemyError as exc:  # never migrated, or migrated to an older schema
            log.info("readiness: reading the revision and robots failed: %s", exc)
            conn.rollback()
            revisions = set(conn.scalars(text("SELECT version_num FROM alembic_version"))) if inspect(
                conn).has_table("alembic_version") else set()
            robots = []
    heads = _code_heads()
    revision = ",".join(sorted(revisions)) or None
    if not revisions:
        return False, "the database has no migration revision: run `crowdgrasp db upgrade`", (revision, robots)
    if revisions != heads:
        return False, (f"the database is at migration {revision}, this release expects {','.join(sorted(heads))}: "
                       "run `crowdgrasp db upgrade`"), (revision, robots)
    return True, f"{engine.dialect.name} at migration {revision}", (revision, robots)


# --- broker -------------------------------------------------------------------------------------

async def _redis_broker(url: str) -> tuple[bool, str, Any]:
    from redis.asyncio import Redis

    client = Redis.from_url(url, socket_connect_timeout=BROKER_TIMEOUT_S, socket_timeout=BROKER_TIMEOUT_S)
    try:
        await client.ping()
        queues = {name: int(await client.llen(name)) for name in QUEUES}
    finally:
        await client.aclose()
    return True, "redis answered PING", queues


def _sqlite_broker(url: str) -> tuple[bool, str, Any]:
    """kombu's SQLite transport: the file (made by the first worker or task) and its queue table."""
    database = make_url(url.removeprefix("sqla+")).database or ""
    path = Path(database)
    if not path.exists():
        return True, f"embedded broker {path.name} not created yet (the first worker or task creates it)", None
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=BROKER_TIMEOUT_S)
    try:
        tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"kombu_queue", "kombu_message"} <= tables:
            return True, f"embedded broker {path.name} has no queues yet", None
        counts = dict(conn.execute(
            "SELECT q.name, COUNT(m.id) FROM kombu_queue q LEFT JOIN kombu_message m "
            "ON m.queue_id = q.id AND m.visible GROUP BY q.name").fetchall())
    finally:
        conn.close()
    return True, f"embedded broker {path.name} readable", {name: int(counts.get(name, 0)) for name in QUEUES}


def _other_broker(url: str) -> tuple[bool, str, Any]:
    from kombu import Connection

    with Connection(url, connect_timeout=BROKER_TIMEOUT_S) as connection:
        connection.ensure_connection(max_retries=1, timeout=BROKER_TIMEOUT_S)
    return True, "broker connection opened", None


async def _broker(url: str) -> tuple[bool, str, Any]:
    if url.startswith(("redis://", "rediss://")):
        return await _redis_broker(url)
    if url.startswith("sqla+sqlite"):
        return await _in_thread(lambda: _sqlite_broker(url))
    return await _in_thread(lambda: _other_broker(url))


# --- workers ------------------------------------------------------------------------------------

def _ping_workers(settings: Settings) -> tuple[bool, str, Any]:
    """A ping on every queue at once (builds and recognitions may be served by different workers),
    then each answer within what is left of the timeout."""
    from celery.exceptions import TimeoutError as NoAnswer

    from backend.core.celery_app import get_celery

    # the sends count against the timeout too: on a slow broker they are part of the wait
    deadline = time.monotonic() + WORKERS_TIMEOUT_S
    celery = get_celery(settings)
    # a ping nobody took in time is dropped by the worker that takes it later
    sent = {queue: celery.send_task("worker.tasks.ping", queue=queue, expires=WORKERS_TIMEOUT_S + 2) for queue in QUEUES}
    answered: dict[str, bool] = {}
    for queue, result in sent.items():
        try:
            # a short poll interval: a database result backend otherwise overshoots the deadline by up to 0.5 s
            result.get(timeout=max(0.05, deadline - time.monotonic()), interval=0.1)
            answered[queue] = True
        except NoAnswer:
            answered[queue] = False
            result.forget()
    silent = [queue for queue, ok in answered.items() if not ok]
    if silent:
        return False, (f"no worker answered on {', '.join(silent)} within {WORKERS_TIMEOUT_S:g} s: is one "
                       f"running with --queues {','.join(silent)}?"), answered
    return True, f"a worker answered on every queue ({', '.join(QUEUES)})", answered


# --- robots -------------------------------------------------------------------------------------

async def _robot(robot_id: int, name: str, bridge_url: str, last_heartbeat_at: datetime | None,
                 scrub: Callable[[str], str]) -> RobotCheckOut:
    result = await _timed(lambda: _bridge(bridge_url), BRIDGE_TIMEOUT_S + 0.5, f"bridge {bridge_url}")
    age = (utcnow() - last_heartbeat_at).total_seconds() if last_heartbeat_at else None
    ok, detail = result.ok, result.detail
    if ok and age is None:
        ok, detail = False, "the bridge accepts connections but has never sent a heartbeat: check its --backend-url and robot token"
    elif ok and age is not None and age > HEARTBEAT_STALE_S:
        ok, detail = False, (f"the bridge accepts connections but its last heartbeat is {age:.0f} s old: "
                             "it cannot reach the API (check its --backend-url and robot token)")
    return RobotCheckOut(robot_id=robot_id, name=name, ok=ok, latency_ms=result.latency_ms, detail=scrub(detail),
                         heartbeat_age_seconds=None if age is None else round(age, 1))


async def _bridge(url: str) -> tuple[bool, str, Any]:
    ok, why = await probe_bridge(url, BRIDGE_TIMEOUT_S)
    return ok, why or f"{url} accepts connections", None


# --- all together -------------------------------------------------------------------------------

def _secrets_of(*urls: str | None) -> list[str]:
    found = []
    for url in urls:
        if not url:
            continue
        try:
            password = make_url(url).password
        except ArgumentError:
            continue
        if password:
            found.append(str(password))
    return found


async def check_readiness(settings: Settings, *, workers: bool = False, robots: bool = True) -> ReadinessOut:
    """Run every check concurrently; none takes longer than its timeout."""
    hidden = _secrets_of(settings.sqlalchemy_url, settings.celery_broker_url, settings.celery_result_backend)

    def scrub(message: str) -> str:
        for secret in hidden:
            message = message.replace(secret, "***")
        return message

    async def database_then_robots() -> tuple[_Timed, list[RobotCheckOut] | None]:
        db = await _timed(lambda: _in_thread(lambda: _database_rows(settings.sqlalchemy_url)), DATABASE_TIMEOUT_S,
                          "the database")
        if not robots:
            return db, None
        if db.extra is None:  # unreachable: the robots are unknown, not fine
            return db, []
        return db, list(await asyncio.gather(*(_robot(robot_id, name, url, heartbeat, scrub)
                                               for robot_id, name, url, heartbeat in db.extra[1])))

    async def no_check() -> _Timed | None:
        return None

    (db, robot_checks), broker, worker_check = await asyncio.gather(
        database_then_robots(),
        _timed(lambda: _broker(settings.celery_broker_url), BROKER_TIMEOUT_S, "the broker"),
        _timed(lambda: _in_thread(lambda: _ping_workers(settings)), WORKERS_OUTER_TIMEOUT_S, "the workers")
        if workers else no_check())
    database_out = DatabaseCheckOut(ok=db.ok, latency_ms=db.latency_ms, detail=scrub(db.detail),
                                    revision=db.extra[0] if db.extra else None)
    broker_out = BrokerCheckOut(ok=broker.ok, latency_ms=broker.latency_ms, detail=scrub(broker.detail),
                                queues=broker.extra)
    workers_out = None if worker_check is None else WorkersCheckOut(
        ok=worker_check.ok, latency_ms=worker_check.latency_ms, detail=scrub(worker_check.detail),
        queues=worker_check.extra)
    failures = [(name, check.detail) for name, check in (("database", database_out), ("broker", broker_out),
                                                          ("workers", workers_out)) if check is not None and not check.ok]
    failures += [(f"robot {r.robot_id} ({r.name})", r.detail) for r in robot_checks or [] if not r.ok]
    for name, why in failures:
        log.warning("readiness: %s failed: %s", name, why)
    return ReadinessOut(
        status="not ready" if failures else "ready",
        detail="; ".join(f"{name}: {why}" for name, why in failures) or "ready",
        checked_at=utcnow(), database=database_out, broker=broker_out, workers=workers_out, robots=robot_checks,
        failed=[name for name, _ in failures])
