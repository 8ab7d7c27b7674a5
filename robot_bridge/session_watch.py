"""Ends control when the backend says the session is over, not only when its MAC's ``end`` passes.

A participant may end a session early, or a researcher may end it; the MAC stays valid until its
``end``, so the bridge asks the backend (``GET /api/v1/robot/session`` with the robot token) which
session is live. No live session, or a live session with another end time, revokes the controller.
If the backend cannot be reached the controller keeps control: the MAC's ``end`` still bounds it.
"""

from __future__ import annotations

import asyncio
import logging
from datetime import datetime
from typing import Any

import httpx

from robot_bridge.server import RosbridgeServer

log = logging.getLogger(__name__)

SESSION_PATH = "/api/v1/robot/session"


def session_still_live(answer: httpx.Response, grant_end: int) -> bool | None:
    """True/False from the backend's answer; None when it says nothing either way (errors)."""
    if answer.status_code == 404:
        return False
    if answer.status_code != 200:
        return None
    ends_at = answer.json().get("ends_at")
    if ends_at is None:  # an unlimited session: its MACs carry a rolling end, nothing to compare
        return True
    return int(datetime.fromisoformat(ends_at).timestamp()) == int(grant_end)


async def watch_sessions(server: RosbridgeServer, backend_url: str, robot_token: str, interval_s: float,
                         stop: asyncio.Event, transport: Any = None) -> None:
    headers = {"Authorization": f"Bearer {robot_token}"}
    async with httpx.AsyncClient(base_url=backend_url, headers=headers, timeout=5.0, transport=transport) as http:
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), timeout=interval_s)
                return
            except TimeoutError:
                pass
            controller = server.controller
            if controller is None or controller.grant is None:
                continue
            try:
                live = session_still_live(await http.get(SESSION_PATH), controller.grant.end)
            except (httpx.HTTPError, ValueError) as exc:
                log.debug("session check failed (%s); control stays until the MAC's end", exc)
                continue
            if live is False and server.controller is controller:
                await server.revoke(controller, "the session has ended on the server: control revoked")
