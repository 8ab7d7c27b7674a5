"""How much one API process takes on at once, and the clear 503 for what it cannot take.

FastAPI runs sync routes and sync dependencies on anyio's thread pool, and every request's database
session takes a connection from the pool on its first query. If more requests are in progress than
there are connections, threads block waiting for a connection while the requests that hold the
connections wait for a thread to run their next step: nothing moves until the pool timeout, and
then everything fails at once. So a request is admitted only while fewer than
``Settings.admitted_requests`` are in progress (fewer than the connections); the rest wait up to
``web_admission_wait_seconds`` for their turn and then get 503 with ``Retry-After``. The thread pool
is sized above the admitted requests, so an admitted request never waits for a thread either.

``/health`` is not admitted through here: it touches nothing and must answer at once whatever the load.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import HTTPException, Request
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

log = logging.getLogger(__name__)

RETRY_AFTER_S = 1


def overloaded(detail: str, retry_after: int = RETRY_AFTER_S) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=503, headers={"Retry-After": str(retry_after)})


class Admission:
    """A counting gate with a bounded wait; one per process (its semaphore follows the running loop)."""

    def __init__(self, limit: int, wait_s: float) -> None:
        self.limit, self.wait_s = limit, wait_s
        self._semaphore: asyncio.Semaphore | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.in_progress = 0
        self.refused = 0

    def _gate(self) -> asyncio.Semaphore:
        loop = asyncio.get_running_loop()
        if self._semaphore is None or self._loop is not loop:
            self._semaphore, self._loop = asyncio.Semaphore(self.limit), loop
        return self._semaphore

    async def acquire(self) -> Ticket | None:
        """A ticket once a place is free, or None after waiting ``wait_s`` in vain."""
        gate = self._gate()
        if gate.locked():
            try:
                await asyncio.wait_for(gate.acquire(), timeout=self.wait_s)
            except TimeoutError:
                self.refused += 1
                return None
        else:
            await gate.acquire()  # free: returns without waiting
        self.in_progress += 1
        return Ticket(self, gate)


class Ticket:
    """One admitted request's place; released once, when the request ends or earlier by the route
    (a long wait that holds no connection: a queue stream, a recognition waiting for a worker)."""

    def __init__(self, admission: Admission, gate: asyncio.Semaphore) -> None:
        self.admission, self._gate, self._held = admission, gate, True

    def release(self) -> None:
        if self._held:
            self._held = False
            self.admission.in_progress -= 1
            self._gate.release()


class AdmissionLimit:
    """ASGI middleware: API requests (but ``/health``) pass only with a ticket from ``admission``.

    The ticket is in ``request.state.admission`` so a route can give it back early.
    """

    def __init__(self, app: ASGIApp, admission: Admission, api_prefix: str) -> None:
        self.app, self.admission = app, admission
        self.prefix = api_prefix.rstrip("/") + "/"
        self.exempt = {self.prefix + "health"}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or not path.startswith(self.prefix) or path in self.exempt:
            await self.app(scope, receive, send)
            return
        ticket = await self.admission.acquire()
        if ticket is None:
            log.warning("at capacity: %s %s refused after %.1f s (%d requests in progress)",
                        scope.get("method"), path, self.admission.wait_s, self.admission.in_progress)
            await overloaded(f"the server is at capacity ({self.admission.limit} requests in progress); "
                             f"retry in {RETRY_AFTER_S} s")(scope, receive, send)
            return
        state: dict[str, Any] = scope.setdefault("state", {})
        state["admission"] = ticket
        try:
            await self.app(scope, receive, send)
        finally:
            ticket.release()
            current = state.get("admission")
            if current is not None and current is not ticket:  # taken again after a suspension
                current.release()


class RecognitionLimit:
    """ASGI middleware: ``POST /recognitions`` beyond the process's in-flight limit is refused before
    its upload is read or parsed (the route checks again, for the requests that got past at once)."""

    def __init__(self, app: ASGIApp, state: Any, limit: int, api_prefix: str) -> None:
        self.app, self.state, self.limit = app, state, limit
        self.path = api_prefix.rstrip("/") + "/recognitions"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (scope["type"] == "http" and scope.get("method") == "POST" and scope.get("path") == self.path
                and self.state.recognitions_in_flight >= self.limit):
            await overloaded(recognitions_busy(self.limit))(scope, receive, send)
            return
        await self.app(scope, receive, send)


def recognitions_busy(limit: int) -> str:
    return f"{limit} recognitions are already waiting for a worker in this server process; retry in {RETRY_AFTER_S} s"


@asynccontextmanager
async def admission_suspended(request: Request) -> AsyncIterator[None]:
    """Give the request's admission place back while it waits for something that needs no database
    (a password hash on the hashing threads), and take one again after, or answer 503."""
    state = request.scope.setdefault("state", {})
    ticket: Ticket | None = state.get("admission")
    if ticket is None:
        yield
        return
    ticket.release()
    try:
        yield
    finally:
        again = await ticket.admission.acquire()
        if again is None:
            raise HTTPException(503, f"the server is at capacity; retry in {RETRY_AFTER_S} s",
                                headers={"Retry-After": str(RETRY_AFTER_S)})
        state["admission"] = again
