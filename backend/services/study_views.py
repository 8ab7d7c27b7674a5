"""What every participant sees of the studies, kept in memory for a moment.

All participants get the same study list (anonymous ones: those that allow them) and the same page of
each study, and a crowd asks for them all the time. Each API process keeps those answers, serialised,
for ``Settings.study_view_cache_seconds``; a new, changed or deleted study or condition, committed by
any process, clears every API process's copy at once (the ``studies`` feed of
``backend.core.change_feed``). The time to live bounds only what time itself changes: a study whose
end date has just passed stays listed for at most that long. Staff answers depend on who asks
(ownership, membership) and are never kept.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from backend.api.responses import json_response
from backend.core.feed_cache import FeedCache

StudyViews = FeedCache[Hashable, bytes]


def make_study_views(ttl_s: float, database_url: str) -> StudyViews:
    return FeedCache("studies", ttl_s, database_url)


async def answer(views: StudyViews, key: Hashable | None, build: Callable[[], bytes]) -> Response:
    """The kept answer for ``key`` (no thread, no query), else ``build()`` on a worker thread, kept
    unless ``key`` is None (an answer that depends on who asks)."""
    if key is not None:
        body = views.get(key)
        if body is not None:
            return json_response(body)
    generation = views.generation
    body = await run_in_threadpool(build)
    if key is not None:
        views.put(key, body, generation)
    return json_response(body)
