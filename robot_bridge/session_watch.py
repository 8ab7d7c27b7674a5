"""Ends control and watching when the backend says the session behind a MAC is over, not only at its ``end``.

A participant or a researcher may end a session early, while its MAC stays valid until ``end``. So:

- **On connect**, before a socket gets control or watch, the bridge asks the backend about its MAC by
  its ``rand`` (``GET /api/v1/robot/grants/{rand}``, robot token). A MAC of an ended session is refused,
  with a status saying so. The answer is remembered for as long as the MAC could verify: the same MAC
  reconnecting seconds later is refused from memory, even while the backend is unreachable.
- **While connected**, the bridge holds ``POST /api/v1/robot/grants/watch`` open with the ``rand`` of
  every connected client; the backend answers as soon as one of their sessions ends, and the bridge
  revokes that MAC's sockets and asks again. The bridge opens the connection (robots sit behind NAT);
  after a failure it retries with backoff, and its first request after a reconnect carries the grants
  connected then, so an end it missed meanwhile is in the first answer.

What the backend cannot vouch for:

- **Unreachable backend**: the MAC is accepted and its own ``end`` bounds it (the robot keeps working
  through a backend outage); the watch asks about it once the backend answers again.
- **A MAC this backend never issued** (404: e.g. a maintenance script holding the shared secret) is
  accepted and bounded by its ``end``, as before. This is no weaker than the secret itself, which can
  mint any MAC. A MAC the backend did vouch for that later answers 404 had its session deleted (with
  its study or participant): it is treated as ended.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote

import httpx

from robot_bridge.auth import Grant
from robot_bridge.server import RosbridgeServer

log = logging.getLogger(__name__)

GRANTS_PATH = "/api/v1/robot/grants/{rand}"
WATCH_PATH = "/api/v1/robot/grants/watch"


@dataclass(frozen=True)
class GateTimings:
    """How the bridge talks to the backend about grants (``BridgeConfig`` holds the values)."""

    check_timeout_s: float = 3.0  # the on-connect question; past it the MAC's end bounds it
    watch_wait_s: float = 10.0  # how long the backend holds a watch request with nothing ended
    retry_initial_s: float = 0.5  # backoff after a failed watch request, doubling...
    retry_max_s: float = 10.0  # ...up to this


class SessionGate:
    """The bridge's ``GrantGate``: the on-connect check and the held-open watch, against one backend."""

    def __init__(self, backend_url: str, robot_token: str, timings: GateTimings = GateTimings(),
                 transport: Any = None, clock: Callable[[], float] = time.time) -> None:
        self.timings = timings
        self.clock = clock
        self.server: RosbridgeServer | None = None
        self._http = httpx.AsyncClient(base_url=backend_url, headers={"Authorization": f"Bearer {robot_token}"},
                                       transport=transport)
        self._ended: dict[str, tuple[int, str]] = {}  # rand -> (the MAC's end, why it ended)
        self._issued: set[str] = set()  # rands the backend vouched for
        self._unissued: set[str] = set()  # rands the backend never issued (maintenance MACs)
        self._changed = asyncio.Event()
        self.answers = 0  # watch answers received
        self.watching: frozenset[str] = frozenset()  # the rands of the watch request in flight (tests wait on it)

    # -- GrantGate ------------------------------------------------------------------------
    async def check(self, grant: Grant) -> str | None:
        self._forget_expired()
        if grant.rand in self._ended:
            return self._refusal(self._ended[grant.rand][1])
        try:
            answer = await self._http.get(GRANTS_PATH.format(rand=quote(grant.rand, safe="")),
                                          timeout=self.timings.check_timeout_s)
        except httpx.HTTPError as exc:
            log.warning("could not ask the backend about MAC %s (%s); its end bounds it", grant.rand[:8], exc)
            return None
        return self._judge_check(grant, answer)

    def clients_changed(self) -> None:
        self._changed.set()

    # -- the watch ------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Hold the watch open until ``stop``: one request at a time, made again when the clients change."""
        backoff = self.timings.retry_initial_s
        try:
            while not stop.is_set():
                rands = self._watched()
                self._changed.clear()
                if not rands:
                    await _first(stop.wait(), self._changed.wait())
                    continue
                try:
                    answer = await _first(self._watch_once(rands), stop.wait(), self._changed.wait())
                except (httpx.HTTPError, ValueError) as exc:
                    # a backend that is down or restarting is routine; one that refuses the token is not
                    level = logging.WARNING if isinstance(exc, httpx.HTTPStatusError) else logging.INFO
                    log.log(level, "grant watch failed (%s); again in %.1f s", exc, backoff)
                    await _first(stop.wait(), asyncio.sleep(backoff))
                    backoff = min(backoff * 2, self.timings.retry_max_s)
                    continue
                backoff = self.timings.retry_initial_s
                if isinstance(answer, list):
                    await self._apply(answer)
        finally:
            await self._http.aclose()

    async def _watch_once(self, rands: list[str]) -> list[dict[str, Any]]:
        wait_s = self.timings.watch_wait_s
        self.watching = frozenset(rands)
        try:
            answer = await self._http.post(WATCH_PATH, json={"rands": rands, "wait_s": wait_s}, timeout=wait_s + 10.0)
        finally:
            self.watching = frozenset()
        if answer.status_code != 200:
            raise httpx.HTTPStatusError(f"HTTP {answer.status_code}: {answer.text[:200]}", request=answer.request,
                                        response=answer)
        grants = answer.json().get("grants")
        if not isinstance(grants, list):
            raise ValueError("the watch answer has no 'grants' list")
        return grants

    async def _apply(self, grants: list[dict[str, Any]]) -> None:
        self.answers += 1
        for state in grants:
            rand, status = state.get("rand"), state.get("status")
            if not isinstance(rand, str):
                continue
            if status == "live":
                self._issued.add(rand)
            elif status == "ended":
                await self._end(rand, plain_reason(state.get("end_reason")))
            elif status == "unknown" and rand in self._issued:
                await self._end(rand, "the session was deleted")
            elif status == "unknown":
                self._unissued.add(rand)  # never issued here: a maintenance MAC, bounded by its end

    async def _end(self, rand: str, reason: str) -> None:
        assert self.server is not None
        end = max((g.end for g in self.server.connected_grants() if g.rand == rand), default=int(self.clock()) + 86400)
        self._ended[rand] = (end, reason)
        revoked = await self.server.revoke_rand(rand, f"the session has ended on the server ({reason})")
        log.info("session of MAC %s ended (%s): %d client(s) revoked", rand[:8], reason, revoked)

    # -- bookkeeping ----------------------------------------------------------------------
    def _judge_check(self, grant: Grant, answer: httpx.Response) -> str | None:
        if answer.status_code in (404, 422):  # 422: a rand this backend could not have issued
            if grant.rand in self._issued:
                self._ended[grant.rand] = (grant.end, "the session was deleted")
                return self._refusal("the session was deleted")
            self._unissued.add(grant.rand)
            log.info("MAC %s was not issued by the backend (a maintenance MAC?): its end bounds it", grant.rand[:8])
            return None
        if answer.status_code != 200:
            log.warning("backend answered %d about MAC %s; its end bounds it", answer.status_code, grant.rand[:8])
            return None
        try:
            body = answer.json()
        except ValueError:
            return None
        if body.get("status") == "ended":
            reason = plain_reason(body.get("end_reason"))
            self._ended[grant.rand] = (grant.end, reason)
            return self._refusal(reason)
        self._issued.add(grant.rand)
        return None

    @staticmethod
    def _refusal(reason: str) -> str:
        return (f"auth: this MAC's session has ended ({reason}); it no longer gives control or watch. "
                "Join again from the study page")

    def _watched(self) -> list[str]:
        """The connected grants the backend may still end: not maintenance MACs, not already ended."""
        if self.server is None:
            return []
        rands = {g.rand for g in self.server.connected_grants()}
        return sorted(r for r in rands if r not in self._unissued and r not in self._ended)

    def _forget_expired(self) -> None:
        """Past its end a MAC no longer verifies, so what is known about it can go."""
        now = self.clock()
        for rand in [r for r, (end, _) in self._ended.items() if end < now]:
            del self._ended[rand]
        connected = {g.rand for g in self.server.connected_grants()} if self.server is not None else set()
        if len(self._issued) + len(self._unissued) > 10_000:  # bounded memory: keep only what is connected
            self._issued &= connected
            self._unissued &= connected


# the backend's machine-readable causes (RobotSession.end_reason), in words for the status message
_CAUSES = {"time_up": "its time was up", "ended_by_participant": "the participant ended it",
           "ended_by_researcher": "a researcher ended it"}


def plain_reason(end_reason: Any) -> str:
    """``ended_by_researcher: left the room`` -> ``a researcher ended it: left the room``."""
    if not isinstance(end_reason, str) or not end_reason:
        return "it was ended"
    cause, _, words = end_reason.partition(": ")
    return _CAUSES.get(cause, cause) + (f": {words}" if words else "")


async def _first(*awaitables: Any) -> Any:
    """Run the awaitables until the first finishes; cancel the rest; return its result (or raise its error)."""
    tasks = [asyncio.ensure_future(a) for a in awaitables]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    return next(iter(done)).result()
