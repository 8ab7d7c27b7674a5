"""Ends control when the backend says the session behind it is over, not only when its MAC's ``end`` passes.

A participant or a researcher may end a session early, while its MAC stays valid until ``end``. So the
bridge asks the backend about the controller's MAC, by its ``rand``
(``GET /api/v1/robot/grants/{rand}`` with the robot token): if the session it was issued for has
ended, control is revoked. A MAC the backend never issued (404: e.g. a maintenance script holding the
shared secret) and an unreachable backend leave control alone: the MAC's ``end`` still bounds it.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import httpx

from robot_bridge.server import RosbridgeServer

log = logging.getLogger(__name__)

GRANTS_PATH = "/api/v1/robot/grants/{rand}"


def session_ended(answer: httpx.Response) -> bool:
    """Whether the backend's answer says the MAC's session is over (anything unclear: no)."""
    if answer.status_code != 200:
        return False
    return answer.json().get("status") == "ended"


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
                ended = session_ended(await http.get(GRANTS_PATH.format(rand=controller.grant.rand)))
            except (httpx.HTTPError, ValueError) as exc:
                log.debug("session check failed (%s); control stays until the MAC's end", exc)
                continue
            if ended and server.controller is controller:
                await server.revoke(controller, "the session has ended on the server: control revoked")
