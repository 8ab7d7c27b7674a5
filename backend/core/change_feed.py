"""Announcing commits that change logins, so that every API process's login cache forgets them.

Imported by ``backend.core.db``, so its hooks are on every session of every process that uses the
database (API, worker, CLI). A commit that changes or deletes a row of ``users`` or ``auth_tokens``:

- clears the caches of this process (those that ``subscribe``d) once it has committed;
- on PostgreSQL sends ``NOTIFY crowdgrasp_logins`` inside the transaction, delivered exactly when it
  commits (never if it rolls back) to the ``LISTEN`` connection of every API process;
- on SQLite touches a stamp file beside the database file, whose modification time every API process
  on the machine compares on each cache hit.

Changes made with raw SQL outside the ORM are not seen: they reach the caches within
``Settings.login_cache_seconds``.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

from sqlalchemy import Connection, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

log = logging.getLogger(__name__)

CHANNEL = "crowdgrasp_logins"
LOGIN_TABLES = frozenset({"users", "auth_tokens"})
_subscribers: set[Callable[[], None]] = set()


def subscribe(clear: Callable[[], None]) -> None:
    _subscribers.add(clear)


def unsubscribe(clear: Callable[[], None]) -> None:
    _subscribers.discard(clear)


def stamp_path(database_url: str) -> Path | None:
    """The SQLite database's stamp file (None for other databases or an in-memory SQLite)."""
    url = make_url(database_url)
    if not url.drivername.startswith("sqlite") or not url.database or url.database == ":memory:":
        return None
    return Path(url.database).with_name(Path(url.database).name + ".logins-changed")


def _changes_logins(session: Session) -> bool:
    return any(getattr(row, "__tablename__", None) in LOGIN_TABLES for row in (*session.dirty, *session.deleted))


@event.listens_for(Session, "before_flush")
def _note_login_changes(session: Session, _context: object, _instances: object) -> None:
    if session.info.get("logins_changed") or not _changes_logins(session):
        return
    session.info["logins_changed"] = True
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text(f"NOTIFY {CHANNEL}"))


@event.listens_for(Session, "after_commit")
def _announce_login_changes(session: Session) -> None:
    if not session.info.pop("logins_changed", False):
        return
    for clear in list(_subscribers):
        clear()
    bind = session.get_bind()
    engine = bind.engine if isinstance(bind, Connection) else bind
    stamp = stamp_path(engine.url.render_as_string(hide_password=False)) if engine.dialect.name == "sqlite" else None
    if stamp is None:
        return
    try:
        stamp.touch()
        os.utime(stamp, ns=(time.time_ns(), time.time_ns()))  # a new mtime even within one clock tick
    except OSError as exc:
        log.warning("login cache: could not touch %s (%s); other processes see the change within their "
                    "cache time", stamp, exc)


@event.listens_for(Session, "after_rollback")
def _forget_noted_changes(session: Session) -> None:
    session.info.pop("logins_changed", None)
