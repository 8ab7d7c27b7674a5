"""Answers from a worker straight back to the API process that waits for them, without polling.

``POST /recognitions`` waits for its answer while the participant waits, so asking Celery's result
backend for it (``AsyncResult.get``) would poll the database every few milliseconds on the embedded
default, and hold a thread per waiting request on any backend. Instead each API process listens on
one reply channel, sends its address with the task (``params["reply_to"]``), and the worker, once it
has the answer, pushes it there; the waiting request is an asyncio future, holding no thread and no
database connection.

Two transports, chosen from the settings:

- ``tcp://127.0.0.1:PORT/SECRET``: a loopback socket the API process listens on (the embedded
  default, where the worker runs on the same machine). The secret, which travels only inside the
  broker, keeps other local programs from answering in the worker's place.
- ``redis://HOST:PORT/DB#CHANNEL``: Redis pub/sub on the broker's (or result backend's) Redis, for
  workers on other machines (production).

A reply that finds no listener (the API process restarted, or the request already timed out) is
dropped: the request that wanted it has answered 503 by then.
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import socket
from typing import Any
from urllib.parse import urlsplit

log = logging.getLogger(__name__)

MAX_REPLY_BYTES = 16 * 1024 * 1024


def redis_url_of(broker_url: str, result_backend: str) -> str | None:
    """The Redis that workers on any host can reach, if the platform runs on one."""
    for url in (broker_url, result_backend):
        if url.startswith(("redis://", "rediss://")):
            return url
    return None


class ReplyListener:
    """One API process's reply channel: ``expect`` a task's answer, then await the future."""

    def __init__(self, redis_url: str | None = None) -> None:
        self.redis_url = redis_url
        self.address = ""
        self._waiting: dict[str, asyncio.Future[dict[str, Any]]] = {}
        self._server: asyncio.AbstractServer | None = None
        self._pubsub: Any = None
        self._reader: asyncio.Task[None] | None = None
        self._secret = secrets.token_urlsafe(16)
        self._channel = ""

    async def start(self) -> None:
        if self.redis_url:
            import redis.asyncio as aioredis

            self._channel = f"crowdgrasp:replies:{self._secret}"
            self._pubsub = aioredis.Redis.from_url(self.redis_url).pubsub(ignore_subscribe_messages=True)
            # Subscribing happens in the reader, which also resubscribes after Redis restarts: the
            # API starts (and answers everything else) while Redis is down.
            self._reader = asyncio.create_task(self._read_redis())
            self.address = f"{self.redis_url}#{self._channel}"
        else:
            self._server = await asyncio.start_server(self._read_socket, "127.0.0.1", 0, limit=MAX_REPLY_BYTES)
            port = self._server.sockets[0].getsockname()[1]
            self.address = f"tcp://127.0.0.1:{port}/{self._secret}"
        log.info("recognition replies arrive on %s", self.address.split("#")[0] if self.redis_url else
                 self.address.rsplit("/", 1)[0])

    async def stop(self) -> None:
        for future in self._waiting.values():
            future.cancel()
        self._waiting.clear()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._reader is not None:
            self._reader.cancel()
        if self._pubsub is not None:
            await self._pubsub.aclose()

    def expect(self, task_id: str) -> asyncio.Future[dict[str, Any]]:
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._waiting[task_id] = future
        return future

    def forget(self, task_id: str) -> None:
        self._waiting.pop(task_id, None)

    @property
    def waiting(self) -> int:
        return len(self._waiting)

    def _deliver(self, raw: bytes) -> None:
        try:
            message = json.loads(raw)
            task_id, answer = str(message["task_id"]), message["answer"]
            if not self.redis_url and not secrets.compare_digest(str(message.get("secret", "")), self._secret):
                log.warning("dropped a reply with the wrong secret for task %s", task_id)
                return
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("dropped an unreadable reply: %s", exc)
            return
        future = self._waiting.pop(task_id, None)
        if future is not None and not future.done():
            future.set_result(answer)

    async def _read_socket(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            line = await reader.readline()
            if line:
                self._deliver(line)
        except (ValueError, ConnectionError) as exc:  # over the limit, or the worker went away mid-reply
            log.warning("dropped a reply: %s", exc)
        finally:
            writer.close()

    async def _read_redis(self) -> None:
        while True:
            try:
                await self._pubsub.subscribe(self._channel)
                async for message in self._pubsub.listen():
                    if message.get("type") == "message":
                        self._deliver(message["data"])
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - Redis down or restarting: subscribe again shortly
                log.warning("recognition reply channel on Redis lost (%s); subscribing again in 1 s", exc)
                await asyncio.sleep(1.0)


_redis_clients: dict[str, Any] = {}


def send_reply(address: str, task_id: str, answer: dict[str, Any]) -> bool:
    """Push a task's answer to the API process waiting at ``address`` (worker side). False when
    nobody is listening any more."""
    try:
        if address.startswith(("redis://", "rediss://")):
            import redis

            url, channel = address.split("#", 1)
            client = _redis_clients.get(url) or _redis_clients.setdefault(url, redis.Redis.from_url(url))
            return bool(client.publish(channel, json.dumps({"task_id": task_id, "answer": answer})))
        parts = urlsplit(address)
        if parts.scheme != "tcp" or parts.hostname is None or parts.port is None:
            log.error("unknown reply address %r for task %s", address, task_id)
            return False
        line = json.dumps({"task_id": task_id, "secret": parts.path.lstrip("/"), "answer": answer}).encode() + b"\n"
        with socket.create_connection((parts.hostname, parts.port), timeout=5) as conn:
            conn.sendall(line)
        return True
    except (OSError, ValueError) as exc:
        log.warning("could not reply to task %s's requester: %s", task_id, exc)
        return False
    except Exception as exc:  # noqa: BLE001 - redis.exceptions.*: the requester has answered 503 by then
        log.warning("could not reply to task %s's requester: %s", task_id, exc)
        return False
