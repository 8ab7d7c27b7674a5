"""The rosbridge v2 protocol server: websockets, the auth gate, session windows, one controller.

What happens after a client is authenticated is up to an ``OpHandler``: ``LocalGraph`` serves the
simulated robot's own topics and services, ``UpstreamProxy`` forwards to a real rosbridge_server.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from robot_bridge.auth import AuthError, Grant, verify_auth
from robot_bridge.connection import STATUS_LEVELS, ClientConnection

log = logging.getLogger(__name__)

POLICY_VIOLATION = 1008


class OpHandler(Protocol):
    """What serves an authenticated client's ops."""

    async def client_joined(self, client: ClientConnection) -> None: ...

    async def handle(self, client: ClientConnection, message: dict[str, Any]) -> None: ...

    async def client_left(self, client: ClientConnection) -> None: ...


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
    ) -> None:
        self.handler = handler
        self.robot_id = robot_id
        self.secret = secret
        self.clock_skew_s = clock_skew_s
        self.default_queue_length = default_queue_length
        self.max_message_bytes = max_message_bytes
        self.send_timeout_s = send_timeout_s
        self.clock = clock
        self.on_control_lost = on_control_lost  # e.g. stop the arms where they are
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
        expiry: asyncio.Task[None] | None = None
        log.info("%r connected", client)
        try:
            async for frame in websocket:
                message = self._decode(client, frame)
                if message is None:
                    continue
                if client.grant is None:
                    if not await self._authenticate(client, message):
                        return
                    expiry = asyncio.get_running_loop().create_task(self._expire(client))
                    await self.handler.client_joined(client)
                    continue
                await self._dispatch(client, message)
        except ConnectionClosed:
            pass
        finally:
            if expiry is not None:
                expiry.cancel()
            self.clients.discard(client)
            if self.controller is client:
                self._lose_control()
            if client.grant is not None:
                await self.handler.client_left(client)
            await client.stop()
            log.info("%r disconnected", client)

    def _decode(self, client: ClientConnection, frame: str | bytes) -> dict[str, Any] | None:
        if isinstance(frame, bytes):
            client.status("error", "binary frames (CBOR/BSON) are not supported; send JSON text")
            return None
        try:
            message = json.loads(frame)
        except ValueError as exc:
            client.status("error", f"malformed JSON: {exc}")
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
        await client.websocket.close(POLICY_VIOLATION, msg[:120])

    async def _authenticate(self, client: ClientConnection, message: dict[str, Any]) -> bool:
        if message["op"] != "auth":
            await self._refuse(client, f"{message['op']}: not authenticated; send an 'auth' op first", _id(message))
            return False
        try:
            grant = verify_auth(message, self.secret, self.robot_id, self.clock(), self.clock_skew_s)
        except AuthError as exc:
            await self._refuse(client, str(exc), _id(message))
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
        try:
            await self.handler.handle(client, message)
        except Exception as exc:  # noqa: BLE001 - a bad op must never take the server down
            log.exception("%r: %s failed", client, op)
            client.status("error", f"{op}: {exc}", _id(message))


def _id(message: dict[str, Any]) -> Any:
    return message.get("id")


def _same_session(a: Grant, b: Grant) -> bool:
    """The same participant's session: same address, level and end. The backend hands out a fresh
    MAC (new rand) when a browser rejoins, so rand may differ."""
    return (a.client, a.end, a.level) == (b.client, b.end, b.level)
