"""One websocket client of the bridge: its grant, its subscriptions and its outgoing queues.

Every subscription has its own bounded deque, so a slow client loses old frames of that topic
instead of holding up the robot or other clients; one sender task per client drains them.
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from robot_bridge.auth import Grant

log = logging.getLogger(__name__)

STATUS_LEVELS = {"none": 0, "error": 1, "warning": 2, "info": 3}
CONTROL_QUEUE_LIMIT = 1000  # service responses and status; overflow means a dead client
_client_numbers = itertools.count(1)


@dataclass
class Subscription:
    """A client's subscription to one topic (several subscribe ids may share it)."""

    topic: str
    type: str | None
    ids: set[str | None] = field(default_factory=set)
    throttle_s: float = 0.0
    queue_length: int = 0
    pending: collections.deque[str] = field(default_factory=collections.deque)
    last_sent: float = 0.0
    dropped: int = 0

    def configure(self, throttle_ms: int, queue_length: int, default_queue_length: int) -> None:
        self.throttle_s = max(throttle_ms, 0) / 1000.0
        self.queue_length = max(queue_length, 0)
        maxlen = self.queue_length if self.queue_length > 0 else default_queue_length
        self.pending = collections.deque(self.pending, maxlen=max(maxlen, 1))


class ClientConnection:
    """Server-side state of one websocket client."""

    def __init__(self, websocket: ServerConnection, default_queue_length: int, send_timeout_s: float) -> None:
        self.websocket = websocket
        self.number = next(_client_numbers)
        self.grant: Grant | None = None
        self.status_level = STATUS_LEVELS["error"]
        self.subscriptions: dict[str, Subscription] = {}
        self.advertised_topics: dict[str, str] = {}  # topic -> type
        self.advertised_services: dict[str, str] = {}
        self.default_queue_length = default_queue_length
        self.send_timeout_s = send_timeout_s
        self._control: collections.deque[str] = collections.deque()
        self._wake = asyncio.Event()
        self._closed = False
        self._sender: asyncio.Task[None] | None = None

    def __repr__(self) -> str:
        level = self.grant.level if self.grant else "unauthenticated"
        return f"<client {self.number} {self.websocket.remote_address} {level}>"

    @property
    def can_control(self) -> bool:
        return self.grant is not None and self.grant.can_control

    def start(self) -> None:
        self._sender = asyncio.get_running_loop().create_task(self._send_loop(), name=f"send-{self.number}")

    async def stop(self) -> None:
        self._closed = True
        self._wake.set()
        if self._sender is not None:
            self._sender.cancel()
            try:
                await self._sender
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - the client is gone anyway
                pass

    # -- outgoing -------------------------------------------------------------------------
    def send(self, message: dict[str, Any]) -> None:
        """Queue a control message (service response, status, call_service to a provider)."""
        if self._closed:
            return
        if len(self._control) >= CONTROL_QUEUE_LIMIT:
            log.warning("%r: control queue full, closing", self)
            self._closed = True
            asyncio.get_running_loop().create_task(self.websocket.close(1011, "client not reading"))
            return
        self._control.append(json.dumps(message, allow_nan=False, separators=(",", ":")))
        self._wake.set()

    def status(self, level: str, msg: str, id: Any = None) -> None:
        """Send a rosbridge ``status`` op if the client's level lets it through."""
        if STATUS_LEVELS.get(level, 1) > self.status_level or self.status_level == 0:
            return
        message: dict[str, Any] = {"op": "status", "level": level, "msg": msg}
        if id is not None:
            message["id"] = id
        self.send(message)

    def deliver(self, topic: str, text: str) -> None:
        """Queue a serialised publish op for one of this client's subscriptions."""
        subscription = self.subscriptions.get(topic)
        if subscription is None or self._closed:
            return
        now = time.monotonic()
        if subscription.queue_length == 0 and subscription.throttle_s > 0:
            # rosbridge semantics: with no queue, a message inside the throttle window is dropped
            if now < subscription.last_sent + subscription.throttle_s or subscription.pending:
                subscription.dropped += 1
                return
        if subscription.pending.maxlen is not None and len(subscription.pending) == subscription.pending.maxlen:
            subscription.dropped += 1
        subscription.pending.append(text)
        self._wake.set()

    def _next_message(self, now: float) -> tuple[str | None, float | None]:
        """The next frame to send, or how long until a throttled one becomes due."""
        if self._control:
            return self._control.popleft(), None
        wait: float | None = None
        # the subscription that has waited longest goes first, so one busy topic cannot starve others
        for subscription in sorted(self.subscriptions.values(), key=lambda s: s.last_sent):
            if not subscription.pending:
                continue
            due = subscription.last_sent + subscription.throttle_s
            if now >= due:
                subscription.last_sent = now
                return subscription.pending.popleft(), None
            wait = due - now if wait is None else min(wait, due - now)
        return None, wait

    async def _send_loop(self) -> None:
        try:
            while not self._closed:
                text, wait = self._next_message(time.monotonic())
                if text is None:
                    self._wake.clear()
                    try:
                        await asyncio.wait_for(self._wake.wait(), timeout=wait)
                    except TimeoutError:
                        pass
                    continue
                try:
                    async with asyncio.timeout(self.send_timeout_s):
                        await self.websocket.send(text)
                except TimeoutError:
                    log.warning("%r: send timed out, closing", self)
                    await self.websocket.close(1011, "client not reading")
                    return
        except ConnectionClosed:
            return
