"""Database engine and sessions (SQLAlchemy 2). SQLite by default, PostgreSQL in production."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import lru_cache

from sqlalchemy import DateTime, Engine, create_engine, event
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.types import TypeDecorator

from backend.core.config import Settings


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite keeps no zone, so store naive UTC)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: object) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given where a UTC datetime is required")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: object) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


class Base(DeclarativeBase):
    pass


def _sqlite_pragmas(dbapi_connection: object, _record: object) -> None:
    cursor = dbapi_connection.cursor()  # type: ignore[attr-defined]
    cursor.execute("PRAGMA foreign_keys=ON")
    # WAL lets the server, the worker and the CLI share one file without "database is locked".
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.close()


@dataclass(frozen=True)
class PoolLimits:
    """How many connections an engine pools, and how long a checkout waits before it fails
    (``sqlalchemy.exc.TimeoutError``, which the API answers with 503). The defaults are SQLAlchemy's,
    for workers and the CLI; the API process takes its own from Settings (``pool_limits``)."""

    size: int = 5
    overflow: int = 10
    timeout_s: float = 30.0


def pool_limits(settings: Settings) -> PoolLimits:
    return PoolLimits(settings.pool_size, settings.pool_overflow, settings.db_pool_timeout_seconds)


def make_engine(url: str, limits: PoolLimits | None = None) -> Engine:
    limits = limits or PoolLimits()
    sizing = {"pool_size": limits.size, "max_overflow": limits.overflow, "pool_timeout": limits.timeout_s}
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 10}, **sizing)
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    # pre_ping: after PostgreSQL restarts, the first checkout of each stale connection reconnects
    # instead of failing a request, so the API recovers by itself once the server is back.
    return create_engine(url, pool_pre_ping=True, **sizing)


@lru_cache
def engine_for(url: str, limits: PoolLimits | None = None) -> Engine:
    return make_engine(url, limits)


@lru_cache
def sessionmaker_for(url: str, limits: PoolLimits | None = None) -> sessionmaker[Session]:
    return sessionmaker(bind=engine_for(url, limits), expire_on_commit=False)


@contextmanager
def session_scope(url: str) -> Iterator[Session]:
    """A session that commits on success and rolls back on any error (for workers and the CLI)."""
    session = sessionmaker_for(url)()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def utcnow() -> datetime:
    return datetime.now(UTC)


# on every session of the process: commits announce what they change to the API processes' caches
from backend.core import change_feed  # noqa: E402, F401
