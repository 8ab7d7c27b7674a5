"""A ``--ros2`` bridge's generic layer in-process: Ros2Runtime + Ros2Graph behind the real protocol server.

No robot profile is attached, so what the tests see is the generic mapping of rosbridge onto rclpy;
the LocalGraph carries one bridge-local topic, as the recorder's grasp events are in a real bridge.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from typing import Any

import roslibpy
from bridge_helpers import ROBOT_ID, SECRET, LoopThread, grant, roslibpy_client

from robot_bridge.graph import LocalGraph
from robot_bridge.ros2.graph import Ros2Graph
from robot_bridge.ros2.runtime import Ros2Runtime
from robot_bridge.server import RosbridgeServer
from tests.ros2.conftest import DOMAIN_ID

LOCAL_TOPIC = "/crowdgrasp/grasp_events"


class GenericBridge:
    """One bridge node on this run's domain; ``close()`` undoes it."""

    def __init__(self, node_name: str = "crowdgrasp_bridge_generic", domain_id: int = DOMAIN_ID) -> None:
        self.loop = LoopThread()
        self.local = LocalGraph()
        self.local.add_topic(LOCAL_TOPIC, "std_msgs/String", robot_publishes=True)
        self.runtime = Ros2Runtime(node_name, domain_id=domain_id)
        self.graph = Ros2Graph(self.runtime, self.local)
        self.server = RosbridgeServer(self.graph, ROBOT_ID, SECRET)

        async def start() -> int:
            self.runtime.start(asyncio.get_running_loop())
            return await self.server.start("127.0.0.1", 0)

        self.port: int = self.loop.run(start())
        self.url = f"ws://127.0.0.1:{self.port}"

    def publish_local(self, data: str) -> None:
        self.loop.call(lambda: self.local.publish(LOCAL_TOPIC, {"data": data}))

    def control_client(self) -> roslibpy.Ros:
        wait_until(lambda: self.server.controller is None, 10, "the previous controller to leave")
        return roslibpy_client(self.port, grant("control"), lambda: self.server.controller is not None)

    def watch_client(self) -> roslibpy.Ros:
        before = self._authenticated()
        return roslibpy_client(self.port, grant("watch"), lambda: self._authenticated() > before)

    def _authenticated(self) -> int:
        return sum(1 for c in list(self.server.clients) if c.grant is not None)

    def close(self) -> None:
        async def stop() -> None:
            await self.server.close()
            await self.graph.close()

        try:
            self.loop.run(stop())
        finally:
            self.runtime.stop()
            self.loop.close()


def wait_until(predicate: Callable[[], Any], timeout: float, what: str) -> None:
    """Poll ``predicate``; fail naming ``what`` when it stays false for ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    assert predicate(), f"timed out after {timeout:.0f} s waiting for {what}"


def auth_raw(ws: Any, level: str = "control") -> None:
    """Authenticate a raw websocket client (no reply on success)."""
    ws.send(json.dumps(grant(level)))
