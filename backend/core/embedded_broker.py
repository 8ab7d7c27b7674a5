"""The embedded broker's channel: kombu's SQL transport with a visibility timeout, as Redis has one.

kombu's SQL transport marks a message invisible when a worker takes it and never looks at it again:
the acknowledgement lives only in the worker's memory. A worker killed mid-task (SIGKILL, out of
memory, power) therefore loses the task for good, and its job stays "running" forever. This channel
records each delivery in ``crowdgrasp_deliveries`` in the same transaction, deletes the message and
its delivery once the task is acknowledged (or rejected), and makes a message visible again when its
delivery is older than ``broker_visibility_timeout_seconds`` without an acknowledgement, so another
worker (or the same one, restarted) runs it. As with Redis, a task still running past the timeout is
delivered a second time: the tasks store their results idempotently.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from kombu.transport.sqlalchemy import Channel as SqlChannel
from kombu.transport.sqlalchemy import Transport as SqlTransport
from kombu.utils.encoding import bytes_to_str
from kombu.utils.json import loads
from sqlalchemy import text

from backend.core.config import get_settings

log = logging.getLogger(__name__)

DELIVERIES = "crowdgrasp_deliveries"
_ready: set[str] = set()
_ready_lock = threading.Lock()


class EmbeddedChannel(SqlChannel):
    """kombu's SQLAlchemy channel whose deliveries come back when no acknowledgement follows."""

    restore_every_s = 5.0

    def __init__(self, connection: Any, **kwargs: Any) -> None:
        super().__init__(connection, **kwargs)
        self.visibility_timeout_s = float(get_settings().broker_visibility_timeout_seconds)
        self._rows: dict[str, int] = {}  # delivery tag -> message row, for this channel's deliveries
        self._last_restore = 0.0
        # A prefork worker polls on its main thread but acknowledges on the pool's result thread:
        # both use this channel's one session, which must never run two transactions at once.
        self._session_lock = threading.RLock()

    def _open(self) -> Any:
        opened = super()._open()
        hostname = self.connection.client.hostname
        if hostname not in _ready:
            with _ready_lock:
                engine = opened[0]
                with engine.begin() as conn:
                    conn.execute(text(f"CREATE TABLE IF NOT EXISTS {DELIVERIES} "
                                      "(message_id INTEGER PRIMARY KEY, delivered_at FLOAT NOT NULL)"))
                _ready.add(hostname)
        return opened

    def _begin(self) -> None:
        if self.session.bind.name == "sqlite":  # take the write lock now, as kombu's own _get does
            self.session.execute(text("BEGIN IMMEDIATE TRANSACTION"))

    def _get(self, queue: str, timeout: Any = None) -> Any:
        """kombu's ``_get`` (kombu 5.7), plus the delivery row written in the same transaction."""
        from kombu.transport.virtual import Empty

        with self._session_lock:
            return self._get_locked(queue, Empty)

    def _get_locked(self, queue: str, Empty: type[Exception]) -> Any:  # noqa: N803 - kombu's exception class
        self._maybe_restore()
        obj = self._get_or_create(queue)
        self._begin()
        try:
            msg = (self.session.query(self.message_cls).with_for_update()
                   .filter(self.message_cls.queue_id == obj.id)
                   .filter(self.message_cls.visible != False)  # noqa: E712 - SQL, not Python
                   .order_by(self.message_cls.sent_at).order_by(self.message_cls.id).limit(1).first())
            if msg is None:
                raise Empty()
            msg.visible = False
            self.session.flush()
            self.session.execute(text(f"DELETE FROM {DELIVERIES} WHERE message_id = :id"), {"id": msg.id})
            self.session.execute(text(f"INSERT INTO {DELIVERIES} (message_id, delivered_at) VALUES (:id, :at)"),
                                 {"id": msg.id, "at": time.time()})
            payload = loads(bytes_to_str(msg.payload))
            self._rows[payload["properties"]["delivery_tag"]] = msg.id
            return payload
        finally:
            self.session.commit()

    def basic_ack(self, delivery_tag: str, multiple: bool = False) -> None:
        super().basic_ack(delivery_tag, multiple)
        self._forget(delivery_tag)

    def basic_reject(self, delivery_tag: str, requeue: bool = False) -> None:
        super().basic_reject(delivery_tag, requeue=requeue)  # a requeue puts a fresh copy (``_restore``)
        self._forget(delivery_tag)

    def _restore(self, message: Any) -> None:
        with self._session_lock:
            super()._restore(message)  # a fresh copy back in the queue (shutdown, reject with requeue)
            self._forget(message.delivery_tag)

    def _put(self, queue: Any, payload: Any, **kwargs: Any) -> Any:  # type: ignore[override]  # as kombu's own
        with self._session_lock:
            return super()._put(queue, payload, **kwargs)

    def _forget(self, delivery_tag: str) -> None:
        """The delivered message is done with: remove it and its delivery."""
        row = self._rows.pop(delivery_tag, None)
        if row is None:
            return
        with self._session_lock:
            self._begin()
            try:
                self.session.execute(text(f"DELETE FROM {DELIVERIES} WHERE message_id = :id"), {"id": row})
                self.session.execute(text(f"DELETE FROM {self.message_tablename} WHERE id = :id"), {"id": row})
            finally:
                self.session.commit()

    def _maybe_restore(self) -> None:
        """Every few seconds: deliveries older than the visibility timeout go back to their queue."""
        now = time.time()
        if now - self._last_restore < min(self.restore_every_s, self.visibility_timeout_s / 2):
            return
        self._last_restore = now
        self._begin()
        try:
            stale = [row for (row,) in self.session.execute(
                text(f"SELECT message_id FROM {DELIVERIES} WHERE delivered_at < :cutoff"),
                {"cutoff": now - self.visibility_timeout_s})]
            for row in stale:
                self.session.execute(text(f"UPDATE {self.message_tablename} SET visible = :yes WHERE id = :id"),
                                     {"yes": True, "id": row})
                self.session.execute(text(f"DELETE FROM {DELIVERIES} WHERE message_id = :id"), {"id": row})
        finally:
            self.session.commit()
        if stale:
            log.warning("re-queued %d task(s) taken by a worker that never acknowledged them within %.0f s",
                        len(stale), self.visibility_timeout_s)


class EmbeddedTransport(SqlTransport):
    """kombu's SQLAlchemy transport with the channel above (``sqla+sqlite://`` names it, see celery_app)."""

    Channel = EmbeddedChannel
    # An idle worker polls its queue table every 0.1 s rather than kombu's 1 s, so a recognition does
    # not wait half a second on average to be picked up (ten small SELECTs a second; a busy worker
    # drains without waiting). Not a transport option: this transport hands those to create_engine.
    polling_interval = 0.1
