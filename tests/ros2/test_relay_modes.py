"""The relay of client topics and services in every mode: sim, upstream (proxy) and ros2.

A topic the controller advertises reaches a watching client; a service the controller advertises is
served by the bridge itself (never sent upstream to fail after 10 s, the bug of issue 12), both to
the controller's own calls and, in ros2 mode, to nodes on the graph; a watcher's call is refused at
once, as for any control service.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import pytest
import roslibpy
from bridge_helpers import ROBOT_ID, SECRET, LoopThread, grant, recv_until, roslibpy_client, wait_for
from websockets.sync.client import connect

from robot_bridge.app import Bridge
from robot_bridge.config import BridgeConfig
from tests.ros2.conftest import Probe
from tests.ros2.generic_harness import GenericBridge, wait_until

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]
PROXY_SECRET = "proxy-secret-0123"


class Mode:
    """One bridge to test the relay on: its port and how to tell its controller is in."""

    def __init__(self, name: str, port: int, server: Any, keys: dict[str, str] | None = None) -> None:
        self.name, self.port, self.server = name, port, server
        self.keys = keys or {}  # the robot id and secret its MACs are made with, when not the default ones
        self.url = f"ws://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LoopThread, Bridge]]:
    """A simulated robot: sim mode, and later the robot behind the proxy."""
    loop = LoopThread()
    bridge = Bridge(BridgeConfig(robot_id=ROBOT_ID, secret=SECRET, port=0, seed=5, spool_dir=tmp_path_factory.mktemp("relay-sim")))
    loop.run(bridge.start(), timeout=90)
    try:
        yield loop, bridge
    finally:
        loop.run(bridge.stop(), timeout=30)
        loop.close()


@pytest.fixture(scope="module")
def proxy(sim: tuple[LoopThread, Bridge], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Mode]:
    """A proxy bridge (upstream mode) in front of the sim; its link then holds the sim's control."""
    loop, upstream = sim
    bridge = Bridge(BridgeConfig(robot_id="proxied-pr2", secret=PROXY_SECRET, port=0, kind="ros",
                                 upstream_url=f"ws://127.0.0.1:{upstream.port}", upstream_secret=SECRET, upstream_robot_id=ROBOT_ID,
                                 spool_dir=tmp_path_factory.mktemp("relay-proxy")))
    port = loop.run(bridge.start(), timeout=30)
    assert wait_for(lambda: bridge.proxy.link.connected.is_set(), timeout=10)
    try:
        yield Mode("upstream", port, bridge.server, {"secret": PROXY_SECRET, "robot_id": "proxied-pr2"})
    finally:
        loop.run(bridge.stop(), timeout=30)


@pytest.fixture(scope="module")
def ros2_bridge() -> Iterator[GenericBridge]:
    bridge = GenericBridge("crowdgrasp_bridge_relay")
    yield bridge
    bridge.close()


def _check_relay(mode: Mode) -> None:
    """The controller provides /relay/echo (std_srvs/Trigger) and /relay/adder (a type with no wheel) and
    talks on /relay/chatter; the calls are answered at once, a watcher hears the topic."""
    assert wait_for(lambda: mode.server.controller is None, timeout=10)
    controller = roslibpy_client(mode.port, grant("control", **mode.keys), lambda: mode.server.controller is not None)
    try:
        echo = roslibpy.Service(controller, "/relay/echo", "std_srvs/Trigger")
        echo.advertise(lambda request, response: response.update({"success": True, "message": "pong"}) or True)
        adder = roslibpy.Service(controller, "/relay/adder", "rospy_tutorials/AddTwoInts")
        adder.advertise(lambda request, response: response.update({"sum": request["a"] + request["b"]}) or True)
        time.sleep(0.3)  # the advertisements reach the bridge before the calls
        started = time.monotonic()
        reply = roslibpy.Service(controller, "/relay/echo", "std_srvs/Trigger").call(roslibpy.ServiceRequest({}), timeout=5)
        assert reply == {"success": True, "message": "pong"}, f"{mode.name}: {reply}"
        total = roslibpy.Service(controller, "/relay/adder", "rospy_tutorials/AddTwoInts").call(
            roslibpy.ServiceRequest({"a": 2, "b": 40}), timeout=5)
        assert total == {"sum": 42}
        assert time.monotonic() - started < 2.0, f"{mode.name}: relayed calls took {time.monotonic() - started:.1f} s"

        with connect(mode.url, open_timeout=5) as ws:
            ws.send(json.dumps(grant("watch", **mode.keys)))
            ws.send(json.dumps({"op": "subscribe", "id": "s1", "topic": "/relay/chatter", "type": "std_msgs/String"}))
            ws.send(json.dumps({"op": "call_service", "id": "c1", "service": "/relay/echo", "args": {}}))
            refused = recv_until(ws, lambda m: m.get("id") == "c1", timeout=3)
            assert refused["result"] is False and "may only watch" in refused["values"], refused
            ws.send(json.dumps({"op": "call_service", "id": "c2", "service": "/rosapi/services", "args": {}}))
            assert "/relay/echo" in recv_until(ws, lambda m: m.get("id") == "c2")["values"]["services"]
            talker = roslibpy.Topic(controller, "/relay/chatter", "std_msgs/String")
            talker.advertise()
            deadline = time.monotonic() + 10
            message = None
            while message is None and time.monotonic() < deadline:
                talker.publish(roslibpy.Message({"data": "relayed"}))
                try:
                    message = recv_until(ws, lambda m: m.get("op") == "publish", timeout=0.2)
                except TimeoutError:
                    pass
            assert message == {"op": "publish", "topic": "/relay/chatter", "msg": {"data": "relayed"}}, mode.name
        echo.unadvertise()
        time.sleep(0.2)
        gone = controller.call_sync_service(roslibpy.Message({"op": "call_service", "id": "gone", "service": "/relay/echo",
                                                              "args": {}}), 15)
        assert "exception" in gone or gone.get("result") is False or "does not exist" in json.dumps(gone), gone
    finally:
        controller.close()


def test_relay_in_sim_mode(sim: tuple[LoopThread, Bridge]) -> None:
    bridge = sim[1]
    assert bridge.port is not None
    _check_relay(Mode("sim", bridge.port, bridge.server))


# the upstream bridge may still hold the previous controller's place for a moment, refusing the
# proxy's link ("robot busy") while it reconnects; a relay that never works fails every try
@pytest.mark.flaky(reruns=2)
def test_relay_in_upstream_mode(proxy: Mode) -> None:
    _check_relay(proxy)


def test_relay_in_ros2_mode(ros2_bridge: GenericBridge, rclpy_node: Probe) -> None:
    _check_relay(Mode("ros2", ros2_bridge.port, ros2_bridge.server))


def test_a_browser_service_in_ros2_mode_answers_the_graph_and_other_clients(ros2_bridge: GenericBridge, rclpy_node: Probe) -> None:
    """The same advertised service reaches a node on DDS and the bridge's own clients."""
    from std_srvs.srv import Trigger

    controller = ros2_bridge.control_client()
    try:
        roslibpy.Service(controller, "/relay/both", "std_srvs/Trigger").advertise(
            lambda request, response: response.update({"success": True, "message": "from the browser"}) or True)
        client = rclpy_node.node.create_client(Trigger, "/relay/both")
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(Trigger.Request())
        wait_until(future.done, 10, "the browser's answer over DDS")
        assert future.result().message == "from the browser"
        local = roslibpy.Service(controller, "/relay/both", "std_srvs/Trigger").call(roslibpy.ServiceRequest({}), timeout=5)
        assert local == {"success": True, "message": "from the browser"}
    finally:
        controller.close()
    wait_until(lambda: not client.service_is_ready(), 10, "the service gone once its provider left")
