"""Announcing commits that change what the API processes keep in memory, so that they forget it.

Three feeds, each named after what it invalidates (or, for ``sessions``, wakes):

- ``logins``: a changed or deleted row of ``users`` or ``auth_tokens`` (a new login is a new key and
  changes nothing already kept);
- ``studies``: a new, changed or deleted row of ``studies`` or ``conditions`` (what a participant's
  study list and study page show).
- ``sessions``: a changed or deleted row of ``sessions`` (a session ended: the bridges' waits on
  ``POST /robot/grants/watch`` look again, ``backend.services.grant_watch``).

Imported by ``backend.core.db``, so its hooks are on every session of every process that uses the
database (API, worker, CLI). A commit that touches a feed's tables:

- calls this process's subscribers of that feed once it has committed;
- on PostgreSQL sends ``NOTIFY crowdgrasp_changes, '<feed>'`` inside the transaction, delivered exactly
  when it commits (never if it rolls back) to the ``LISTEN`` connection of every API process
  (``PostgresListener``);
- on SQLite touches the feed's stamp file beside the database file, whose modification time every API
  process on the machine compares on each cache hit (a ``stat``, about a microsecond).

Changes made with raw SQL outside the ORM are not seen: they reach the caches within their time to live.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

from sqlalchemy import Connection, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

log = logging.getLogger(__name__)

CHANNEL = "crowdgrasp_changes"
# feed -> (its tables, whether a new row changes it)
FEEDS: dict[str, tuple[frozenset[str], bool]] = {
    "logins": (frozenset({"users", "auth_tokens"}), False),
    "studies": (frozenset({"studies", "conditions"}), True),
    "sessions": (frozenset({"sessions"}), False),  # a session ended: bridges' long-polls look again
}
_subscribers: dict[str, set[Callable[[], None]]] = {feed: set() for feed in FEEDS}


def subscribe(feed: str, clear: Callable[[], None]) -> None:
    _subscribers[feed].add(clear)


def unsubscribe(feed: str, clear: Callable[[], None]) -> None:
    _subscribers[feed].discard(clear)


def announce(feeds: set[str] | None = None) -> None:
    """Call this process's subscribers of ``feeds`` (None: of every feed)."""
    for feed in FEEDS if feeds is None else feeds:
        for clear in list(_subscribers[feed]):
            clear()


def stamp_path(database_url: str, feed: str) -> Path | None:
    """The feed's stamp file of a SQLite database (None for other databases or an in-memory SQLite)."""
    url = make_url(database_url)
    if not url.drivername.startswith("sqlite") or not url.database or url.database == ":memory:":
        return None
    return Path(url.database).with_name(f"{Path(url.database).name}.{feed}-changed")


def _changed_feeds(session: Session) -> set[str]:
    changed_tables = {getattr(row, "__tablename__", None) for row in (*session.dirty, *session.deleted)}
    new_tables = {getattr(row, "__tablename__", None) for row in session.new}
    return {feed for feed, (tables, new_counts) in FEEDS.items()
            if tables & changed_tables or (new_counts and tables & new_tables)}


@event.listens_for(Session, "before_flush")
def _note_changes(session: Session, _context: object, _instances: object) -> None:
    noted: set[str] = session.info.setdefault("changed_feeds", set())
    fresh = _changed_feeds(session) - noted
    if not fresh:
        return
    noted |= fresh
    if session.get_bind().dialect.name == "postgresql":
        for feed in sorted(fresh):
            session.execute(text(f"NOTIFY {CHANNEL}, '{feed}'"))


@event.listens_for(Session, "after_commit")
def _announce_changes(session: Session) -> None:
    feeds: set[str] = session.info.pop("changed_feeds", set())
    if not feeds:
        return
    announce(feeds)
    bind = session.get_bind()
    engine = bind.engine if isinstance(bind, Connection) else bind
    if engine.dialect.name != "sqlite":
        return
    url = engine.url.render_as_string(hide_password=False)
    for feed in feeds:
        stamp = stamp_path(url, feed)
        if stamp is None:
            continue
        try:
            stamp.touch()
            os.utime(stamp, ns=(time.time_ns(), time.time_ns()))  # a new mtime even within one clock tick
        except OSError as exc:
            log.warning("change feed: could not touch %s (%s); other processes see the change within their "
                        "cache time", stamp, exc)


@event.listens_for(Session, "after_rollback")
def _forget_noted_changes(session: Session) -> None:
    session.info.pop("changed_feeds", None)


class PostgresListener:
    """``LISTEN crowdgrasp_changes`` on a connection of its own, on a thread of its own: each
    notification calls this process's subscribers of its feed. A lost connection calls every feed's
    (a change may have been missed meanwhile) and is made again after a second."""

    def __init__(self, database_url: str) -> None:
        url = make_url(database_url).set(drivername="postgresql")
        self._dsn = url.render_as_string(hide_password=False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.listening = threading.Event()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="change-feed-listener", daemon=True)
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
                    announce()  # anything committed before LISTEN took effect is not in the caches
                    self.listening.set()
                    while not self._stop.is_set():
                        for notice in connection.notifies(timeout=1.0):
                            announce({notice.payload} if notice.payload in FEEDS else None)
            except Exception as exc:  # noqa: BLE001 - the database went away: clear, wait, listen again
                self.listening.clear()
                announce()
                log.info("change feed: listening failed (%s); again in 1 s", exc)
                self._stop.wait(1.0)
