"""What every participant sees of the studies, kept in memory for a moment.

All participants get the same study list (anonymous ones: those that allow them) and the same page of
each study, and a crowd asks for them all the time. Each API process keeps those answers, serialised,
for ``Settings.study_view_cache_seconds``; a new, changed or deleted study or condition, committed by
any process, clears every API process's copy at once (the ``studies`` feed of
``backend.core.change_feed``). The time to live bounds only what time itself changes: a study whose
end date has just passed stays listed for at most that long. Staff answers depend on who asks
(ownership, membership) and are never kept.

When a kept answer is only past its time to live, one request rebuilds it while the others get the
kept one (the time-bounded staleness above, a build longer); when there is none (first use, or cleared
by a change), the requests that find it missing wait for one build between them instead of each
making its own: at a few hundred reads a second a build of tens of milliseconds would otherwise run
many times over, holding threads and the interpreter while the crowd waits.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Hashable

from starlette.concurrency import run_in_threadpool

from backend.core.change_feed import PostgresListener
from backend.core.feed_cache import FeedCache


class StudyViews:
    """Serialised participant answers by key, with one build at a time per key and cache generation."""

    def __init__(self, ttl_s: float, database_url: str) -> None:
        self.cache: FeedCache[Hashable, bytes] = FeedCache("studies", ttl_s, database_url)
        self._builds: dict[tuple[int, Hashable], asyncio.Future[bytes]] = {}

    @property
    def listener(self) -> PostgresListener | None:
        return self.cache.listener

    def start(self) -> None:
        self.cache.start()

    def stop(self) -> None:
        self.cache.stop()

    async def answer(self, key: Hashable | None, build: Callable[[], bytes]) -> bytes:
        """The kept answer for ``key`` (no thread, no query), else ``build()`` on a worker thread, kept
        unless ``key`` is None (an answer that depends on who asks). ``build`` uses the calling request's
        database session, so a build always runs for a request that waits for it."""
        if key is None:
            return await run_in_threadpool(build)
        body = self.cache.get(key)
        if body is not None:
            return body
        generation = self.cache.generation
        running = self._builds.get((generation, key))
        if running is not None:
            stale = self.cache.stale(key)
            # past its time only (a change would have cleared it): the kept answer, while it is rebuilt
            return stale if stale is not None else await asyncio.shield(running)
        flight: asyncio.Future[bytes] = asyncio.get_running_loop().create_future()
        self._builds[(generation, key)] = flight
        try:
            body = await run_in_threadpool(build)
        except BaseException as exc:
            flight.set_exception(exc)
            flight.exception()  # a failure nobody else waited for is not "never retrieved"
            raise
        else:
            flight.set_result(body)
            self.cache.put(key, body, generation)
            return body
        finally:
            del self._builds[(generation, key)]


def make_study_views(ttl_s: float, database_url: str) -> StudyViews:
    return StudyViews(ttl_s, database_url)
