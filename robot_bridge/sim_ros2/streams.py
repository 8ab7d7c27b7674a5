"""A sensor feed rendered on its own thread, only while somebody subscribes, at a set rate."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

IDLE_POLL_S = 0.1  # how soon a new subscriber's first frame starts rendering
RETRY_AFTER_ERROR_S = 1.0


class FeedStream:
    """Calls ``produce()`` and publishes its message at ``rate_hz`` while ``publisher`` has subscribers.

    Rendering costs tens of milliseconds a frame, so an unwatched feed costs nothing: the count of
    matched subscriptions is polled instead.
    """

    def __init__(self, name: str, publisher: Any, rate_hz: float, produce: Callable[[], Any]) -> None:
        if rate_hz <= 0:
            raise ValueError(f"{name}: the rate must be positive, not {rate_hz}")
        self.name = name
        self.publisher = publisher
        self.period = 1.0 / rate_hz
        self.produce = produce
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sim-ros2-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)

    def _watched(self) -> bool:
        try:
            return bool(self.publisher.get_subscription_count())
        except Exception:  # noqa: BLE001 - the node is going away
            return False

    def _run(self) -> None:
        next_due = time.monotonic()
        while not self._stop.is_set():
            if not self._watched():
                self._stop.wait(IDLE_POLL_S)
                next_due = time.monotonic()
                continue
            try:
                self.publisher.publish(self.produce())
                self.sent += 1
            except Exception as exc:  # noqa: BLE001 - a render process that died must not end the feed silently
                if self._stop.is_set():
                    return
                log.error("feed %s failed: %s", self.name, exc)
                self._stop.wait(RETRY_AFTER_ERROR_S)
                continue
            next_due = max(next_due + self.period, time.monotonic())
            self._stop.wait(max(next_due - time.monotonic(), 0.0))
