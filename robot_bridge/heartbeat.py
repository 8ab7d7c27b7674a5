"""Tells the backend every few seconds how the bridge is doing, for the researchers' robot health page.

``POST /api/v1/robot/heartbeat`` (robot token) with the simulation rate (physics steps per wall-clock
second since the last beat; null for a real robot), the grasp records waiting in the spool and the
clients connected now. A backend that does not answer is skipped until the next beat: the heartbeat
never holds up the bridge.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

import httpx

log = logging.getLogger(__name__)

HEARTBEAT_PATH = "/api/v1/robot/heartbeat"


class StepRate:
    """Steps per second between successive readings of a step counter (e.g. ``SimWorld.steps``)."""

    def __init__(self, read_steps: Callable[[], int], clock: Callable[[], float] = time.monotonic) -> None:
        self._read, self._clock = read_steps, clock
        self._last = (read_steps(), clock())

    def __call__(self) -> float | None:
        steps, now = self._read(), self._clock()
        last_steps, last_time = self._last
        self._last = (steps, now)
        elapsed = now - last_time
        return round((steps - last_steps) / elapsed, 1) if elapsed > 0 else None


async def send_heartbeats(backend_url: str, robot_token: str, interval_s: float, stop: asyncio.Event,
                          report: Callable[[], dict[str, Any]], transport: Any = None) -> None:
    """Post ``report()`` (``sim_rate_hz``, ``spooled_records``, ``connected_clients``) at once and then
    every ``interval_s`` until ``stop`` is set."""
    headers = {"Authorization": f"Bearer {robot_token}"}
    async with httpx.AsyncClient(base_url=backend_url, headers=headers, timeout=min(5.0, interval_s),
                                 transport=transport) as http:
        refused_before: set[int] = set()
        while not stop.is_set():
            try:
                answer = await http.post(HEARTBEAT_PATH, json=report())
                if answer.status_code != 200 and answer.status_code not in refused_before:
                    # Once per kind of refusal (an older backend without the endpoint answers 404 each time).
                    refused_before.add(answer.status_code)
                    log.warning("heartbeat refused by the backend: %s %s", answer.status_code, answer.text[:200])
            except httpx.HTTPError as exc:
                log.debug("heartbeat not delivered (%s); next try in %.0f s", exc, interval_s)
            try:
                await asyncio.wait_for(stop.wait(), timeout=interval_s)
            except TimeoutError:
                pass
