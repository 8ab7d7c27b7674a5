"""What a bridge learns about the MACs of its connected clients: is the session behind each still live?

A bridge holds ``POST /robot/grants/watch`` open with the ``rand`` of every connected client's MAC;
the answer comes as soon as one of them is no longer live (its session ended, or was deleted), else
after the wait with all live, and the bridge asks again at once. The answer is about state, not
events, so nothing is missed across a backend restart or a change of worker process: the bridge's
next request (sent after a reconnect, with the grants connected then) is answered from the database.

The wait wakes on the ``sessions`` change feed (``backend.core.change_feed``): at once for a commit in
this process, by PostgreSQL ``NOTIFY`` from other API processes, by the SQLite stamp file from other
processes on the machine; and it reads the database again every ``RECHECK_S`` whatever the feed said
(a session deleted with its study or user, a change made with raw SQL).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Iterable

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from backend.core.db import utcnow
from backend.core.feed_cache import FeedCache
from backend.models import RobotSession, SessionGrant, SessionStatus
from backend.schemas import GrantStateOut

TICK_S = 0.05  # how often a wait looks at the feed's change counter (an integer compare, a stat on SQLite)
RECHECK_S = 1.0  # a wait reads the database at least this often, whatever the feed said
DISCONNECT_CHECK_S = 0.5  # a bridge that went away stops its wait within this


class SessionChanges:
    """Counts committed changes to ``sessions`` rows, from this process and (through the change feed)
    from the others. A ``FeedCache`` that keeps nothing is used for its feed plumbing: its generation
    goes up on each clear, and a clear is what a change does."""

    def __init__(self, database_url: str) -> None:
        self._feed: FeedCache[str, None] = FeedCache("sessions", 3600.0, database_url)
        self._feed.start()  # PostgreSQL: make sure this process LISTENs

    def generation(self) -> int:
        self._feed.get("")  # SQLite: compares the stamp file, and clears on another process's change
        return self._feed.generation

    def stop(self) -> None:
        self._feed.stop()


def grant_states(db: Session, robot_id: int, rands: Iterable[str]) -> list[GrantStateOut]:
    """Each rand's state for this robot: live, ended (a session past its end counts as ended, even
    before the reaper marks it) or unknown (never issued here for this robot, or its session deleted)."""
    wanted = list(dict.fromkeys(rands))
    rows = db.execute(
        select(SessionGrant.rand, RobotSession.id, RobotSession.status, RobotSession.ends_at, RobotSession.end_reason)
        .join(RobotSession, RobotSession.id == SessionGrant.session_id)
        .where(SessionGrant.robot_id == robot_id, SessionGrant.rand.in_(wanted))).all()
    now = utcnow()
    found: dict[str, GrantStateOut] = {}
    for rand, session_id, status, ends_at, end_reason in rows:
        if status == SessionStatus.live and ends_at is not None and ends_at <= now:
            found[rand] = GrantStateOut(rand=rand, status="ended", session_id=session_id, end_reason="time_up")
        else:
            found[rand] = GrantStateOut(rand=rand, status="live" if status == SessionStatus.live else "ended",
                                        session_id=session_id, end_reason=end_reason)
    return [found.get(rand) or GrantStateOut(rand=rand, status="unknown") for rand in wanted]


def _read_states(make_session: sessionmaker[Session], robot_id: int, rands: list[str]) -> list[GrantStateOut]:
    with make_session() as db:  # a session of its own per look: no connection is held across the wait
        return grant_states(db, robot_id, rands)


async def wait_for_change(make_session: sessionmaker[Session], changes: SessionChanges, robot_id: int,
                          rands: list[str], wait_s: float,
                          disconnected: Callable[[], Awaitable[bool]]) -> list[GrantStateOut]:
    """The rands' states as soon as one is not live, or after ``wait_s`` (or when the bridge went away)."""
    deadline = time.monotonic() + wait_s
    last_disconnect_check = time.monotonic()
    while True:
        seen = changes.generation()
        states = await asyncio.to_thread(_read_states, make_session, robot_id, rands)
        if any(s.status != "live" for s in states) or time.monotonic() >= deadline:
            return states
        look_again = min(deadline, time.monotonic() + RECHECK_S)
        while time.monotonic() < look_again and changes.generation() == seen:
            await asyncio.sleep(TICK_S)
            if time.monotonic() - last_disconnect_check >= DISCONNECT_CHECK_S:
                last_disconnect_check = time.monotonic()
                if await disconnected():
                    return states
