"""The rosbridge v2 protocol server: websockets, the auth gate, session windows, one controller.

What happens after a client is authenticated is up to an ``OpHandler``: ``LocalGraph`` serves the
simulated robot's own topics and services, ``UpstreamProxy`` forwards to a real rosbridge_server.
"""

from __future__ import annotations

import asyncio
import fnmatch
import json
import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from robot_bridge.auth import AuthError, Grant, shown, verify_auth
from robot_bridge.connection import STATUS_LEVELS, ClientConnection
from robot_bridge.graph import normalise_name

log = logging.getLogger(__name__)

POLICY_VIOLATION = 1008


class OpHandler(Protocol):
    """What serves an authenticated client's ops."""

    async def client_joined(self, client: ClientConnection) -> None: ...

    async def handle(self, client: ClientConnection, message: dict[str, Any]) -> None: ...

    async def client_left(self, client: ClientConnection) -> None: ...


class GrantGate(Protocol):
    """Asks the backend about a MAC when its socket authenticates, and hears when its session ends."""

    async def check(self, grant: Grant) -> str | None:
        """Why the grant is refused (its session has ended), or None to accept it."""
        ...

    def clients_changed(self) -> None:
        """The set of authenticated clients changed (one joined or left)."""
        ...


class RosbridgeServer:
    """Accepts websocket clients, authenticates them and hands their ops to ``handler``."""

    def __init__(
        self,
        handler: OpHandler,
        robot_id: str,
        secret: str,
        clock_skew_s: float = 30.0,
        default_queue_length: int = 4,
        max_message_bytes: int = 8 * 1024 * 1024,
        send_timeout_s: float = 10.0,
        clock: Callable[[], float] = time.time,
        on_control_lost: Callable[[], None] | None = None,
        auth_timeout_s: float = 10.0,
        publish_topics: tuple[str, ...] | None = None,
        gate: GrantGate | None = None,
    ) -> None:
        """``publish_topics``: the topics (``fnmatch`` patterns) a controller may advertise and publish,
        None for any; ``gate``: the backend's word on each MAC (None: the MAC's ``end`` alone bounds it)."""
        self.handler = handler
        self.robot_id = robot_id
        self.secret = secret
        self.clock_skew_s = clock_skew_s
        self.default_queue_length = default_queue_length
        self.max_message_bytes = max_message_bytes
        self.send_timeout_s = send_timeout_s
        self.clock = clock
        self.on_control_lost = on_control_lost  # e.g. stop the arms where they are
        self.auth_timeout_s = auth_timeout_s
        self.publish_topics = publish_topics
        self.gate = gate
        self.clients: set[ClientConnection] = set()
        self.controller: ClientConnection | None = None
        self._server: Server | None = None
        self.port: int | None = None

    async def start(self, host: str, port: int) -> int:
        """Listen; returns the bound port (useful with port 0)."""
        self._server = await serve(
            self._serve_client,
            host,
            port,
            max_size=self.max_message_bytes,
            ping_interval=20,
            ping_timeout=20,
            compression=None,  # JPEG frames do not compress; deflate would only cost CPU
        )
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("rosbridge server for robot:%s listening on %s:%d", self.robot_id, host, self.port)
        return self.port

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    # -- per client -----------------------------------------------------------------------
    async def _serve_client(self, websocket: ServerConnection) -> None:
        client = ClientConnection(websocket, self.default_queue_length, self.send_timeout_s)
        client.start()
        self.clients.add(client)
        loop = asyncio.get_running_loop()
        expiry: asyncio.Task[None] | None = None
        auth_deadline: asyncio.Task[None] | None = loop.create_task(self._close_unauthenticated(client))
        log.info("%r connected", client)
        try:
            async for frame in websocket:
                message = self._decode(client, frame)
                if message is None:
                    continue
                if client.grant is None:
                    if auth_deadline is not None:  # an auth op (or a refused op) came: the deadline is met
                        auth_deadline.cancel()
                        auth_deadline = None
                    if not await self._authenticate_safely(client, message):
                        return
                    expiry = loop.create_task(self._expire(client))
                    await self.handler.client_joined(client)
                    if self.gate is not None:
                        self.gate.clients_changed()
                    continue
                await self._dispatch(client, message)
        except ConnectionClosed:
            pass
        finally:
            for task in (expiry, auth_deadline):
                if task is not None:
                    task.cancel()
            self.clients.discard(client)
            if self.controller is client:
                self._lose_control()
            if client.grant is not None:
                await self.handler.client_left(client)
                if self.gate is not None:
                    self.gate.clients_changed()
            await client.stop()
            log.info("%r disconnected", client)

    async def _close_unauthenticated(self, client: ClientConnection) -> None:
        """A socket that has not sent its ``auth`` op in time is closed: idle sockets cost the robot."""
        await asyncio.sleep(self.auth_timeout_s)
        if client.grant is None:
            await self._refuse(client, f"no 'auth' op within {self.auth_timeout_s:g} s of connecting: closing", None)

    def _decode(self, client: ClientConnection, frame: str | bytes) -> dict[str, Any] | None:
        if isinstance(frame, bytes):
            client.status("error", "binary frames (CBOR/BSON) are not supported; send JSON text")
            return None
        try:
            message = json.loads(frame)
        except ValueError as exc:
            client.status("error", f"malformed JSON: {exc}")
            return None
        except RecursionError:  # thousands of nested arrays or objects: no op is shaped like that
            client.status("error", "malformed JSON: nested too deeply")
            return None
        if not isinstance(message, dict):
            client.status("error", "a message must be a JSON object")
            return None
        if "id" in message and not isinstance(message["id"], (str, int, float)):
            message["id"] = json.dumps(message["id"])
        if not isinstance(message.get("op"), str):
            client.status("error", "message has no 'op'", _id(message))
            return None
        return message

    async def _refuse(self, client: ClientConnection, msg: str, id: Any) -> None:
        """Tell the client why, give the sender a moment to flush, then close."""
        log.warning("%r refused: %s", client, msg)
        client.status("error", msg, id)
        await asyncio.sleep(0.05)
        await client.websocket.close(POLICY_VIOLATION, _close_reason(msg))

    async def _authenticate_safely(self, client: ClientConnection, message: dict[str, Any]) -> bool:
        """``_authenticate``, and whatever it did not foresee refuses the client instead of crashing its handler."""
        try:
            return await self._authenticate(client, message)
        except ConnectionClosed:
            raise
        except Exception:  # noqa: BLE001 - a hostile auth op must get a status, not a 1011
            log.exception("%r: auth op could not be checked", client)
            await self._refuse(client, "auth: the auth op could not be checked; send the fields the backend issued",
                               _id(message))
            return False

    async def _authenticate(self, client: ClientConnection, message: dict[str, Any]) -> bool:
        if message["op"] != "auth":
            await self._refuse(client, f"{shown(message['op'])}: not authenticated; send an 'auth' op first", _id(message))
            return False
        try:
            grant = verify_auth(message, self.secret, self.robot_id, self.clock(), self.clock_skew_s)
        except AuthError as exc:
            await self._refuse(client, str(exc), _id(message))
            return False
        if self.gate is not None:
            # before control or watch is given: an ended session's MAC must not get even a moment of either
            refusal = await self.gate.check(grant)
            if refusal is not None:
                await self._refuse(client, refusal, _id(message))
                return False
        if grant.can_control and self.controller is not None and self.controller is not client:
            previous = self.controller
            if previous.grant is not None and _same_session(previous.grant, grant):
                # the same participant reconnecting (e.g. a browser reload): the new socket takes over
                previous.status("error", "control taken over by a newer connection of this session")
                await asyncio.sleep(0.05)
                await previous.websocket.close(POLICY_VIOLATION, "replaced by a newer connection")
            else:
                await self._refuse(client, "robot busy: another participant is in control", _id(message))
                return False
        client.grant = grant
        if grant.can_control:
            self.controller = client
        log.info("%r authenticated until %d", client, grant.end)
        return True

    async def _expire(self, client: ClientConnection) -> None:
        """At the session's end, say so and close: the grant (control or watch) is over."""
        assert client.grant is not None
        await asyncio.sleep(max(client.grant.end - self.clock(), 0.0))
        ended = time.strftime("%H:%M:%S UTC", time.gmtime(client.grant.end))
        msg = f"session ended at {ended}: {client.grant.level} revoked"
        if self.controller is client:
            self._lose_control()
        await self._refuse(client, msg, None)

    async def revoke(self, client: ClientConnection, msg: str) -> None:
        """End a client's grant before its MAC's end (the backend ended the session): say why, close."""
        if self.controller is client:
            self._lose_control()
        await self._refuse(client, msg, None)

    async def revoke_rand(self, rand: str, why: str) -> int:
        """End every connected client's grant of the MAC with this ``rand`` (``why``: "the session has
        ended on the server (…)"; each client is told which level it loses); returns how many there were."""
        holders = [c for c in self.clients if c.grant is not None and c.grant.rand == rand]
        await asyncio.gather(*(self.revoke(c, f"{why}: {c.grant.level} revoked") for c in holders if c.grant))
        return len(holders)

    def connected_grants(self) -> list[Grant]:
        return [c.grant for c in self.clients if c.grant is not None]

    def _lose_control(self) -> None:
        self.controller = None
        if self.on_control_lost is not None:
            try:
                self.on_control_lost()
            except Exception:  # noqa: BLE001 - losing a controller must not break the server
                log.exception("on_control_lost failed")

    async def _dispatch(self, client: ClientConnection, message: dict[str, Any]) -> None:
        op = message["op"]
        if op == "auth":
            client.status("error", "auth: already authenticated", _id(message))
            return
        if op == "set_level":
            level = message.get("level")
            if level in STATUS_LEVELS:
                client.status_level = STATUS_LEVELS[level]
            return
        if client.grant is not None and client.grant.end <= self.clock():
            return  # the expiry task is about to close this client
        if op in ("advertise", "publish") and not self._may_publish(message.get("topic")):
            client.status("error", f"{op}: {shown(str(message.get('topic')), 80)} is not a topic this robot's "
                          f"interface takes; a controller may publish {', '.join(self.publish_topics or ())}",
                          _id(message))
            return
        try:
            await self.handler.handle(client, message)
        except Exception as exc:  # noqa: BLE001 - a bad op must never take the server down
            log.exception("%r: %s failed", client, op)
            client.status("error", f"{op}: {exc}", _id(message))


    def _may_publish(self, topic: Any) -> bool:
        """Whether the allow-list lets a controller advertise or publish ``topic`` (a malformed topic
        passes here: the handler answers it with its own error)."""
        if self.publish_topics is None or not isinstance(topic, str) or not topic:
            return True
        name = normalise_name(topic)  # what the handlers resolve it to
        return any(fnmatch.fnmatchcase(name, pattern) for pattern in self.publish_topics)


def _close_reason(msg: str) -> str:
    """A websocket close reason: at most 123 bytes of UTF-8, so ASCII cut to 120 characters."""
    return msg.encode("ascii", "replace").decode("ascii")[:120]


def _id(message: dict[str, Any]) -> Any:
    return message.get("id")


def _same_session(a: Grant, b: Grant) -> bool:
    """The same participant's session: same address, level and end. The backend hands out a fresh
    MAC (new rand) when a browser rejoins, so rand may differ."""
    return (a.client, a.end, a.level) == (b.client, b.end, b.level)
