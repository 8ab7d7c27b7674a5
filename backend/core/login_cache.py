"""Recently checked logins, per API process, so that an authenticated read costs no login query.

Every authenticated request resolves its bearer token (or cookie) to a user. Without a cache that is
a query, an ORM load of two rows and a thread hop on every request: about 40% of a read's cost in
the API. The cache keeps, per token digest, the columns of the token and of its user for a few
seconds (``Settings.login_cache_seconds``) and builds the two rows from them, attached to the
request's session without a query, so routes use (and change) them as if loaded.

A cached login must never outlive a change to it: a logout, a deactivated account, a new role, a
changed name. Any commit that changes or deletes a ``User`` or ``AuthToken`` row, in any process
(API, worker, CLI), therefore clears the cache of every API process on the database: the ``logins``
feed of ``backend.core.change_feed`` (at once in the committing process; in the others by a
``NOTIFY`` on PostgreSQL, a stamp file on SQLite).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import datetime
from typing import Any, TypeVar

from sqlalchemy.orm import Session, attributes, make_transient_to_detached

from backend.core.change_feed import PostgresListener
from backend.core.feed_cache import FeedCache
from backend.models import AuthToken, User

log = logging.getLogger(__name__)
Row = TypeVar("Row")

_TOKEN_COLUMNS = tuple(c.key for c in AuthToken.__table__.columns)
_USER_COLUMNS = tuple(c.key for c in User.__table__.columns)


@dataclass(frozen=True)
class CachedLogin:
    token: dict[str, Any]
    user: dict[str, Any]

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


class LoginCache:
    """Token digest -> the login's columns, for ``ttl_s`` seconds (0: nothing is kept), forgotten on any
    change to an account or a login (the ``logins`` change feed)."""

    def __init__(self, ttl_s: float, database_url: str) -> None:
        self._cache: FeedCache[str, CachedLogin] = FeedCache("logins", ttl_s, database_url)

    @property
    def generation(self) -> int:
        return self._cache.generation

    @property
    def listener(self) -> PostgresListener | None:
        return self._cache.listener

    def start(self) -> None:
        self._cache.start()

    def stop(self) -> None:
        self._cache.stop()

    def get(self, digest: str, now: datetime) -> CachedLogin | None:
        entry = self._cache.get(digest)
        if entry is not None and entry.expires_at <= now:  # past the login's own expiry
            self._cache.discard(digest)
            return None
        return entry

    def put(self, digest: str, token: AuthToken, generation: int) -> None:
        """Keep a login read from the database, unless the cache was cleared since ``generation``."""
        if token.revoked:
            return
        self._cache.put(digest, CachedLogin({k: getattr(token, k) for k in _TOKEN_COLUMNS},
                                            {k: getattr(token.user, k) for k in _USER_COLUMNS}), generation)

    def clear(self) -> None:
        self._cache.clear()
