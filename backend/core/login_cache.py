"""Recently checked logins, per API process, so that an authenticated read costs no login query.

Every authenticated request resolves its bearer token (or cookie) to a user. Without a cache that is
a query, an ORM load of two rows and a thread hop on every request: about 40% of a read's cost in
the API. The cache keeps, per token digest, the columns of the token and of its user for a few
seconds (``Settings.login_cache_seconds``) and builds the two rows from them, attached to the
request's session without a query, so routes use (and change) them as if loaded.

A cached login must never outlive a change to it: a logout, a deactivated account, a new role, a
changed name. Any commit that changes or deletes a ``User`` or ``AuthToken`` row, in any process
(API, worker, CLI), therefore clears the cache of every API process on the database:

- in the committing process at once (an ``after_commit`` event on every session);
- in the others through the database itself: on PostgreSQL a ``NOTIFY`` sent in the same
  transaction (delivered exactly when it commits) to the ``LISTEN`` connection of each API process;
  on SQLite, whose processes share one machine, a stamp file beside the database file whose
  modification time each process compares on every cache hit (a ``stat``, about a microsecond).

A clear that happens while a request is between its query and storing the result is not undone by
that store: entries are stored only if no clear happened since the query began (a generation count).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, attributes, make_transient_to_detached

from backend.core import login_changes
from backend.core.login_changes import CHANNEL, stamp_path
from backend.models import AuthToken, User

log = logging.getLogger(__name__)
Row = TypeVar("Row")

MAX_ENTRIES = 50_000  # a bound on memory (about 1 kB an entry); beyond it the cache starts over
_TOKEN_COLUMNS = tuple(c.key for c in AuthToken.__table__.columns)
_USER_COLUMNS = tuple(c.key for c in User.__table__.columns)


@dataclass(frozen=True)
class CachedLogin:
    token: dict[str, Any]
    user: dict[str, Any]
    stored_at: float

    @property
    def expires_at(self) -> datetime:
        return self.token["expires_at"]

    def attach(self, db: Session) -> AuthToken:
        """The token row, its user loaded, as persistent objects of ``db`` (no query is made)."""
        user = _loaded(User, self.user)
        token = _loaded(AuthToken, self.token)
        attributes.set_committed_value(token, "user", user)
        db.add(user)
        db.add(token)
        return token


def _loaded(cls: type[Row], values: dict[str, Any]) -> Row:
    """An instance as a query would have loaded it: its columns set without change history (so a route
    that changes one makes an UPDATE of that column only), detached until added to a session."""
    instance: Row = cls.__mapper__.class_manager.new_instance()  # type: ignore[attr-defined]
    instance.__dict__.update(values)
    make_transient_to_detached(instance)
    return instance


def _mtime(path: Path | None) -> int:
    if path is None:
        return 0
    try:
        return os.stat(path).st_mtime_ns
    except FileNotFoundError:
        return 0


class LoginCache:
    """Token digest -> the login's columns, for ``ttl_s`` seconds (0: nothing is kept)."""

    def __init__(self, ttl_s: float, database_url: str) -> None:
        self.ttl_s = ttl_s
        self._entries: dict[str, CachedLogin] = {}
        self._generation = 0
        self._lock = threading.Lock()
        self._stamp = stamp_path(database_url)
        self._stamp_seen = _mtime(self._stamp)
        self._listener: PostgresListener | None = None
        if ttl_s > 0 and make_url(database_url).drivername.startswith("postgresql"):
            self._listener = PostgresListener(database_url, self.clear)
        login_changes.subscribe(self.clear)

    @property
    def generation(self) -> int:
        return self._generation

    def start(self) -> None:
        if self._listener is not None:
            self._listener.start()

    def stop(self) -> None:
        if self._listener is not None:
            self._listener.stop()
        login_changes.unsubscribe(self.clear)

    def get(self, digest: str, now: datetime) -> CachedLogin | None:
        if self.ttl_s <= 0:
            return None
        if self._stamp is not None:
            seen = _mtime(self._stamp)
            if seen != self._stamp_seen:
                self._stamp_seen = seen
                self.clear()
                return None
        entry = self._entries.get(digest)
        if entry is None:
            return None
        if time.monotonic() - entry.stored_at > self.ttl_s or entry.expires_at <= now:
            self._entries.pop(digest, None)
            return None
        return entry

    def put(self, digest: str, token: AuthToken, generation: int) -> None:
        """Keep a login read from the database, unless the cache was cleared since ``generation``."""
        if self.ttl_s <= 0 or token.revoked:
            return
        entry = CachedLogin({k: getattr(token, k) for k in _TOKEN_COLUMNS},
                            {k: getattr(token.user, k) for k in _USER_COLUMNS}, time.monotonic())
        with self._lock:
            if generation != self._generation:
                return
            if len(self._entries) >= MAX_ENTRIES:
                self._entries.clear()
            self._entries[digest] = entry

    def clear(self) -> None:
        with self._lock:
            self._generation += 1
            self._entries.clear()


class PostgresListener:
    """``LISTEN crowdgrasp_logins`` on a connection of its own, on a thread of its own: each
    notification clears the cache. A lost connection clears it too (a change may have been missed)
    and is made again after a second."""

    def __init__(self, database_url: str, on_change: Any) -> None:
        url = make_url(database_url).set(drivername="postgresql")
        self._dsn = url.render_as_string(hide_password=False)
        self._on_change = on_change
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.listening = threading.Event()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="login-cache-listener", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3)

    def _run(self) -> None:
        import psycopg

        while not self._stop.is_set():
            try:
                with psycopg.connect(self._dsn, autocommit=True, connect_timeout=5) as connection:
                    connection.execute(f"LISTEN {CHANNEL}")
                    self._on_change()  # anything committed before LISTEN took effect is not in the cache
                    self.listening.set()
                    while not self._stop.is_set():
                        for _ in connection.notifies(timeout=1.0):
                            self._on_change()
            except Exception as exc:  # noqa: BLE001 - the database went away: clear, wait, listen again
                self.listening.clear()
                self._on_change()
                log.info("login cache: listening for login changes failed (%s); again in 1 s", exc)
                self._stop.wait(1.0)
