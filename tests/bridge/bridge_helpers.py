"""Shared helpers for the bridge tests: MAC grants and an asyncio loop in a background thread."""

from __future__ import annotations

import asyncio
import json
import math
import secrets
import threading
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet as p
import roslibpy

from robot_bridge.auth import compute_mac

SECRET = "abcdefghijklmnop"
ROBOT_ID = "pr2-test"
BASE_LINK_Z = 0.051  # base_link above base_footprint (the sim's world frame)


def grant(level: str = "control", *, end_in: float = 600, t_offset: float = 0, secret: str = SECRET,
          robot_id: str = ROBOT_ID, rand: str | None = None, client: str = "10.0.0.7") -> dict[str, Any]:
    """The auth fields the backend would issue."""
    now = int(time.time())
    t, end = now + int(t_offset), now + int(end_in)
    rand = rand or secrets.token_hex(8)
    dest = f"robot:{robot_id}"
    mac = compute_mac(secret, client, dest, rand, t, level, end)
    return {"op": "auth", "mac": mac, "client": client, "dest": dest, "rand": rand, "t": t, "level": level, "end": end}


class LoopThread:
    """An asyncio event loop on its own thread, for driving async servers from sync tests."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="test-loop", daemon=True)
        self.thread.start()

    def run(self, coroutine: Coroutine[Any, Any, Any], timeout: float = 30) -> Any:
        future: Future[Any] = asyncio.run_coroutine_threadsafe(coroutine, self.loop)
        return future.result(timeout)

    def call(self, function: Callable[[], Any], timeout: float = 10) -> Any:
        async def wrapper() -> Any:
            return function()

        return self.run(wrapper(), timeout)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()


def recv_json(ws: Any, timeout: float = 5.0) -> dict[str, Any]:
    return json.loads(ws.recv(timeout=timeout))


def recv_until(ws: Any, predicate: Callable[[dict[str, Any]], bool], timeout: float = 5.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("no matching message")
        message = recv_json(ws, remaining)
        if predicate(message):
            return message


def wait_for(predicate: Callable[[], bool], timeout: float = 5.0, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


class Driver:
    """Teleoperates the robot through roslibpy the way the UI does."""

    def __init__(self, world: Any, ros: Any, side: str) -> None:
        self.world, self.side = world, side
        self.goal = roslibpy.Topic(ros, f"/{side}_arm_pose_goal", "geometry_msgs/PoseStamped")
        self.gripper = roslibpy.Topic(ros, f"/{side}_gripper_controller/command", "pr2_controllers_msgs/Pr2GripperCommand")
        self.statuses: list[str] = []  # what the robot said about each goal, for failure messages
        roslibpy.Topic(ros, "/crowdgrasp/goal_status", "std_msgs/String").subscribe(lambda m: self.statuses.append(m["data"]))

    def move(self, x: float, y: float, z: float, yaw: float = 0.0, timeout: float = 12.0) -> None:
        """Top-down pose of the tool frame, in base_link."""
        q = p.getQuaternionFromEuler([0, math.pi / 2, yaw])
        self.goal.publish(roslibpy.Message({
            "header": {"frame_id": "base_link"},
            "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": dict(zip("xyzw", q))}}))
        target = np.array([x, y, z + BASE_LINK_Z])
        reached = wait_for(lambda: np.linalg.norm(self.tool_position() - target) < 0.012
                           and self.world.arms[self.side].goal is None, timeout=timeout)
        assert reached, f"arm did not reach {target}: at {self.tool_position()}; goal status: {self.statuses[-3:]}"

    def tool_position(self) -> np.ndarray:
        return np.asarray(self.world.latest.link_poses[self.world.scene.links[f"{self.side}_gripper_tool_frame"]][0])

    def grip(self, gap: float, max_effort: float = 50.0) -> None:
        self.gripper.publish(roslibpy.Message({"position": gap, "max_effort": max_effort}))


def roslibpy_client(port: int, auth: dict[str, Any], is_authenticated: Callable[[], bool]) -> roslibpy.Ros:
    """A roslibpy client that has authenticated.

    roslibpy 2.1.0's ``Ros.authenticate`` sends the auth op from a 'ready' handler that can run after
    ops the caller sends as soon as ``run()`` returns, and the bridge refuses (and closes on) any op
    before auth. So the auth op is sent first, explicitly, and the server is asked to confirm it.
    """
    client = roslibpy.Ros(host="127.0.0.1", port=port)
    client.run(timeout=10)
    client.send_on_ready(roslibpy.Message(auth))
    assert wait_for(is_authenticated, timeout=10), "bridge did not accept the auth op"
    return client


ROUND_FRUIT = ("plastic_orange", "plastic_apple", "plastic_lemon", "plastic_peach")


@dataclass
class Pickup:
    """A fruit the robot holds, lifted clear of the table, and what it took."""

    index: int  # the object's index in the simulated world
    side: str  # "l" or "r"
    height: float  # the object's height above the table top (m)
    events: list[dict[str, Any]]  # /crowdgrasp/grasp_events so far (and from now on)

    @property
    def captured(self) -> dict[str, Any]:
        return next(e for e in self.events if e["type"] == "captured")


def pick_up_fruit(world: Any, ros: Any, capture_timeout: float = 15.0) -> Pickup:
    """Grasp and lift the round fruit nearest the arms' easy reach, the way a participant would."""
    from robot_bridge.sim.scene import TABLE_TOP_Z

    names = world.spec.object_names
    fruit = [i for i, n in enumerate(names) if n in ROUND_FRUIT]
    index = min(fruit, key=lambda i: abs(world.latest.object_poses[i][0][0] - 0.48)
                + abs(abs(world.latest.object_poses[i][0][1]) - 0.1))
    low, high = p.getAABB(world.scene.objects[index], physicsClientId=world.client)
    x, y, height = (low[0] + high[0]) / 2, (low[1] + high[1]) / 2, high[2] - TABLE_TOP_Z
    side = "l" if y > 0 else "r"
    events: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/crowdgrasp/grasp_events", "std_msgs/String").subscribe(lambda m: events.append(json.loads(m["data"])))
    driver = Driver(world, ros, side)
    table_z = TABLE_TOP_Z - BASE_LINK_Z
    driver.grip(0.09)
    driver.move(x, y, table_z + height + 0.12)
    driver.move(x, y, table_z + max(0.015, height * 0.5))
    driver.grip(0.0)
    assert wait_for(lambda: any(e["type"] == "grasped" for e in events), timeout=5), events
    driver.move(x, y, table_z + height + 0.15)
    assert wait_for(lambda: any(e["type"] == "captured" for e in events), timeout=capture_timeout), events
    return Pickup(index, side, height, events)
