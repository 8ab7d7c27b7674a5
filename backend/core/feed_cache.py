"""A small in-process cache that forgets everything whenever its change feed says its tables changed.

Used by the API's hot paths (``backend.core.login_cache``, ``backend.services.study_views``): values
are kept for ``ttl_s`` seconds at most, and a committed change to the feed's tables, from any
process, clears the cache of every API process (``backend.core.change_feed``). A clear that happens
while a request is between reading the database and storing what it read is not undone by that store:
``put`` takes the ``generation`` read before the query and stores nothing if a clear came since.
"""

from __future__ import annotations

import os
import random
import threading
import time
from pathlib import Path
from typing import Generic, TypeVar

from sqlalchemy.engine import make_url

from backend.core import change_feed

K = TypeVar("K")
V = TypeVar("V")
MAX_ENTRIES = 50_000  # a bound on memory; beyond it the cache starts over
JITTER = 0.25  # an entry lives between (1 - JITTER) and 1 times the time to live

_listeners: dict[str, tuple[change_feed.PostgresListener, int]] = {}  # database URL -> listener, users
_listeners_lock = threading.Lock()


def _mtime(path: Path | None) -> int:
    if path is None:
        return 0
    try:
        return os.stat(path).st_mtime_ns
    except FileNotFoundError:
        return 0


class FeedCache(Generic[K, V]):
    """Key -> value for up to ``ttl_s`` seconds (0: nothing is kept), cleared by the ``feed``'s changes."""

    def __init__(self, feed: str, ttl_s: float, database_url: str) -> None:
        self.feed, self.ttl_s, self.database_url = feed, ttl_s, database_url
        self._entries: dict[K, tuple[V, float]] = {}
        self._generation = 0
        self._lock = threading.Lock()
        self._stamp = change_feed.stamp_path(database_url, feed)
        self._stamp_seen = _mtime(self._stamp)
        self._listens = ttl_s > 0 and make_url(database_url).drivername.startswith("postgresql")
        self._started = False
        change_feed.subscribe(feed, self.clear)

    @property
    def generation(self) -> int:
        return self._generation

    @property
    def listener(self) -> change_feed.PostgresListener | None:
        """This process's ``LISTEN`` connection for the database, once started (PostgreSQL only)."""
        entry = _listeners.get(self.database_url)
        return entry[0] if entry else None

    def start(self) -> None:
        """On PostgreSQL: make sure this process listens for other processes' changes."""
        if not self._listens or self._started:
            return
        self._started = True
        with _listeners_lock:
            listener, users = _listeners.get(self.database_url, (None, 0))
            if listener is None:
                listener = change_feed.PostgresListener(self.database_url)
                listener.start()
            _listeners[self.database_url] = (listener, users + 1)

    def stop(self) -> None:
        change_feed.unsubscribe(self.feed, self.clear)
        if not self._started:
            return
        self._started = False
        with _listeners_lock:
            listener, users = _listeners[self.database_url]
            if users <= 1:
                del _listeners[self.database_url]
                listener.stop()
            else:
                _listeners[self.database_url] = (listener, users - 1)

    def get(self, key: K) -> V | None:
        if self.ttl_s <= 0:
            return None
        if self._stamp is not None:
            seen = _mtime(self._stamp)
            if seen != self._stamp_seen:
                self._stamp_seen = seen
                self.clear()
                return None
        entry = self._entries.get(key)
        if entry is None or time.monotonic() - entry[1] > self.ttl_s:
            return None
        return entry[0]

    def stale(self, key: K) -> V | None:
        """The value kept for ``key`` even past its time to live (never one a change cleared), for a
        caller that may serve it while a fresh one is built."""
        entry = self._entries.get(key)
        return entry[0] if entry is not None else None

    def put(self, key: K, value: V, generation: int) -> None:
        """Keep ``value``, unless the cache was cleared since ``generation`` was read."""
        if self.ttl_s <= 0:
            return
        with self._lock:
            if generation != self._generation:
                return
            if len(self._entries) >= MAX_ENTRIES:
                self._entries.clear()
            # backdated by up to a quarter of the time to live: entries kept in the same moment (a
            # crowd's logins at a study's start) do not all expire, and miss, in the same moment again
            self._entries[key] = (value, time.monotonic() - random.uniform(0.0, JITTER * self.ttl_s))

    def discard(self, key: K) -> None:
        self._entries.pop(key, None)

    def clear(self) -> None:
        with self._lock:
            self._generation += 1
            self._entries.clear()
