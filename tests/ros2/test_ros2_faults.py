"""Bad input and faults on the ``--ros2`` bridge: unknown types, misfit messages, a 1 kHz publisher,
two bridges on one domain, a node that goes away and comes back."""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest
import roslibpy
from bridge_helpers import recv_until
from websockets.sync.client import connect

from tests.ros2.conftest import Probe
from tests.ros2.generic_harness import LOCAL_TOPIC, GenericBridge, auth_raw, wait_until

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def bridge() -> Iterator[GenericBridge]:
    bridge = GenericBridge("crowdgrasp_bridge_faults")
    yield bridge
    bridge.close()


def test_unknown_types_get_an_error_naming_the_package(bridge: GenericBridge) -> None:
    with connect(bridge.url) as ws:
        auth_raw(ws)
        ws.send(json.dumps({"op": "subscribe", "id": "tf", "topic": "/tf", "type": "tf2_msgs/TFMessage"}))
        reply = recv_until(ws, lambda m: m.get("id") == "tf")
        assert reply["op"] == "status" and reply["level"] == "error"
        assert "tf2_msgs" in reply["msg"] and "no PyPI wheel" in reply["msg"]
        ws.send(json.dumps({"op": "subscribe", "id": "odom", "topic": "/odom", "type": "nav_msgs/msg/Odometry"}))
        assert "pip install ros-nav-msgs" in recv_until(ws, lambda m: m.get("id") == "odom")["msg"]
        ws.send(json.dumps({"op": "subscribe", "id": "typo", "topic": "/x", "type": "std_msgs/Strin"}))
        assert "has no msg named Strin" in recv_until(ws, lambda m: m.get("id") == "typo")["msg"]
        ws.send(json.dumps({"op": "subscribe", "id": "none", "topic": "/nobody_publishes_this"}))
        assert "does not exist and no type was given" in recv_until(ws, lambda m: m.get("id") == "none")["msg"]
        ws.send(json.dumps({"op": "call_service", "id": "srv", "service": "/s", "type": "rospy_tutorials/AddTwoInts", "args": {}}))
        status = recv_until(ws, lambda m: m.get("id") == "srv" and m["op"] == "status")
        assert "pip install ros-rospy-tutorials" in status["msg"]
        response = recv_until(ws, lambda m: m.get("id") == "srv" and m["op"] == "service_response")
        assert response["result"] is False
        ws.send(json.dumps({"op": "call_service", "id": "gone", "service": "/no/such/service"}))
        assert "does not exist" in recv_until(ws, lambda m: m.get("id") == "gone", timeout=10)["values"]
        # the bridge is still up and answering
        ws.send(json.dumps({"op": "call_service", "id": "ok", "service": "/rosapi/topics"}))
        assert recv_until(ws, lambda m: m.get("id") == "ok")["result"] is True


def test_a_message_that_does_not_fit_names_the_field(bridge: GenericBridge, rclpy_node: Probe) -> None:
    from sensor_msgs.msg import JointState

    heard: list[Any] = []
    rclpy_node.node.create_subscription(JointState, "/misfit", heard.append, 10)
    with connect(bridge.url) as ws:
        auth_raw(ws)
        ws.send(json.dumps({"op": "advertise", "id": "adv", "topic": "/misfit", "type": "sensor_msgs/JointState"}))
        wait_until(lambda: rclpy_node.node.count_publishers("/misfit") > 0, 10, "the bridge's publisher")
        for id, msg, expected in (
            ("p1", {"name": ["a"], "position": ["not a number"]}, "field 'position[0]': expected a number"),
            ("p2", {"header": {"stamp": {"sec": "soon"}}}, "field 'header.stamp.sec': expected an integer"),
            ("p3", {"header": {"stamp": {"nanosec": -1}}}, "field 'header.stamp.nanosec': -1 is out of range for uint32"),
            ("p4", {"nmae": ["a"]}, "field 'nmae': sensor_msgs/JointState has no such field"),
            ("p5", {"name": "a"}, "field 'name': expected a list"),
        ):
            ws.send(json.dumps({"op": "publish", "id": id, "topic": "/misfit", "msg": msg}))
            reply = recv_until(ws, lambda m, id=id: m.get("id") == id)
            assert reply["level"] == "error" and expected in reply["msg"], reply
        ws.send(json.dumps({"op": "publish", "id": "good", "topic": "/misfit", "msg": {"name": ["a"], "position": [1]}}))
        wait_until(lambda: heard, 10, "the good message after the bad ones")
    assert [list(m.position) for m in heard] == [[1.0]]  # nothing of the misfits was published


def test_a_1khz_publisher_leaves_the_bridge_responsive(bridge: GenericBridge, make_rclpy_node: Any) -> None:
    from std_msgs.msg import String

    node = make_rclpy_node("flood")
    fast = node.node.create_publisher(String, "/fast", 10)
    slow = node.node.create_publisher(String, "/slow", 10)
    counter = iter(range(10**9))
    node.node.create_timer(0.001, lambda: fast.publish(String(data=str(next(counter)))))
    node.node.create_timer(0.1, lambda: slow.publish(String(data="tick")))
    throttled: list[dict[str, Any]] = []
    unthrottled: list[dict[str, Any]] = []
    ticks: list[dict[str, Any]] = []
    controller = bridge.control_client()
    watcher = bridge.watch_client()
    stack = contextlib.ExitStack()
    try:
        stalled = stack.enter_context(connect(bridge.url, close_timeout=0.5))  # subscribes, then never reads
        auth_raw(stalled, "watch")
        stalled.send(json.dumps({"op": "subscribe", "id": "stalled", "topic": "/fast", "type": "std_msgs/String"}))
        roslibpy.Topic(controller, "/fast", "std_msgs/String", throttle_rate=100).subscribe(throttled.append)
        roslibpy.Topic(watcher, "/fast", "std_msgs/String").subscribe(unthrottled.append)
        roslibpy.Topic(watcher, "/slow", "std_msgs/String").subscribe(ticks.append)
        # discovery of the flooding node and the bridge's re-matching take seconds on a loaded machine; the
        # measurement below starts only once every subscriber hears its topic
        wait_until(lambda: throttled and len(unthrottled) > 50 and ticks, 30, "frames of /fast and /slow")
        start_throttled, start_ticks, start_unthrottled = len(throttled), len(ticks), len(unthrottled)
        latencies = []
        started = time.monotonic()
        while time.monotonic() - started < 2.0:
            t0 = time.monotonic()
            assert "/fast" in controller.get_topics()
            latencies.append(time.monotonic() - t0)
        elapsed = time.monotonic() - started
        throttled_rate = (len(throttled) - start_throttled) / elapsed
        assert throttled_rate <= 11.5, f"throttle_rate 100 ms not honoured: {throttled_rate:.1f} Hz"
        assert throttled_rate >= 5, f"throttled subscriber starved: {throttled_rate:.1f} Hz"
        assert (len(ticks) - start_ticks) / elapsed >= 7, "the 10 Hz topic of another client fell behind"
        # the roslibpy client shares this process with the publisher: on a busy machine it reads a few hundred a second
        assert (len(unthrottled) - start_unthrottled) / elapsed >= 100, "the unthrottled subscriber got too little"
        assert max(latencies) < 1.0 and sorted(latencies)[len(latencies) // 2] < 0.2, f"rosapi latency {max(latencies):.2f} s"
        queued = [len(sub.pending) for client in bridge.server.clients for sub in client.subscriptions.values()]
        assert max(queued) <= 4, f"a subscription's queue grew past its bound: {queued}"  # drop-oldest, default 4
    finally:
        stack.close()
        controller.close()
        watcher.close()


def test_unsubscribes_during_a_flood_leave_the_bridge_hearing_dds(bridge: GenericBridge, make_rclpy_node: Any) -> None:
    """Each unsubscribe destroys a DDS subscription (with its QoS event handler) while the executor spins; at
    1 kHz it rebuilds its wait set a thousand times a second, so some destruction lands mid-build (rclpy 9.1
    then raised out of spin() and the bridge heard nothing more from DDS)."""
    from std_msgs.msg import String

    node = make_rclpy_node("churn_flood")
    fast = node.node.create_publisher(String, "/churn", 10)
    sent = [0]

    def publish() -> None:
        sent[0] += 1
        fast.publish(String(data=str(sent[0])))

    node.node.create_timer(0.001, publish)
    with connect(bridge.url) as ws:
        auth_raw(ws, "watch")
        ws.send(json.dumps({"op": "subscribe", "id": "first", "topic": "/churn", "type": "std_msgs/String"}))
        recv_until(ws, lambda m: m.get("topic") == "/churn", timeout=30)  # the flood is discovered
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(1e-5)  # threads switch often: a destruction lands inside the executor's wait-set build
        try:
            for round in range(60):
                ws.send(json.dumps({"op": "unsubscribe", "topic": "/churn"}))
                time.sleep(0.01)
                ws.send(json.dumps({"op": "subscribe", "id": f"again-{round}", "topic": "/churn", "type": "std_msgs/String"}))
                time.sleep(0.02)
        finally:
            sys.setswitchinterval(switch_interval)
        assert bridge.runtime.spinning, "the executor stopped"
        after_churn = sent[0]
        recv_until(ws, lambda m: m.get("topic") == "/churn" and int(m["msg"]["data"]) > after_churn, timeout=10)


def test_two_bridges_on_one_domain(bridge: GenericBridge, rclpy_node: Probe) -> None:
    """Each bridge's local topics stay its own; both reach the same graph."""
    from std_msgs.msg import String

    other = GenericBridge("crowdgrasp_bridge_second")
    try:
        publisher = rclpy_node.node.create_publisher(String, "/shared_graph", 10)
        first_client, second_client = bridge.control_client(), other.control_client()
        try:
            mine: list[dict[str, Any]] = []
            theirs: list[dict[str, Any]] = []
            roslibpy.Topic(first_client, LOCAL_TOPIC, "std_msgs/String").subscribe(mine.append)
            roslibpy.Topic(second_client, LOCAL_TOPIC, "std_msgs/String").subscribe(theirs.append)
            shared_a: list[dict[str, Any]] = []
            shared_b: list[dict[str, Any]] = []
            roslibpy.Topic(first_client, "/shared_graph", "std_msgs/String").subscribe(shared_a.append)
            roslibpy.Topic(second_client, "/shared_graph", "std_msgs/String").subscribe(shared_b.append)
            # a new participant's discovery takes ~3 s idle, and over 10 s at load 13 on 2 cores (seen)
            deadline = time.monotonic() + 30
            while not (shared_a and shared_b) and time.monotonic() < deadline:
                publisher.publish(String(data="to both"))
                time.sleep(0.05)
            assert shared_a and shared_b, f"both bridges hear the graph (first: {len(shared_a)}, second: {len(shared_b)})"
            time.sleep(0.2)
            bridge.publish_local("first bridge's event")
            other.publish_local("second bridge's event")
            wait_until(lambda: mine and theirs, 5, "each bridge's own grasp event")
            time.sleep(0.3)
            assert mine == [{"data": "first bridge's event"}] and theirs == [{"data": "second bridge's event"}]
        finally:
            first_client.close()
            second_client.close()
    finally:
        other.close()


def test_a_node_going_away_and_coming_back(bridge: GenericBridge, make_rclpy_node: Any) -> None:
    from std_msgs.msg import String

    got: list[dict[str, Any]] = []
    client = bridge.control_client()
    try:
        roslibpy.Topic(client, "/comes_and_goes", "std_msgs/String").subscribe(got.append)
        for round in ("first", "second"):
            node = make_rclpy_node(f"comes_and_goes_{round}")
            publisher = node.node.create_publisher(String, "/comes_and_goes", 10)
            deadline = time.monotonic() + 10
            while not any(m["data"] == round for m in got) and time.monotonic() < deadline:
                publisher.publish(String(data=round))
                time.sleep(0.05)
            assert any(m["data"] == round for m in got), f"the {round} node's messages"
            node.close()
            wait_until(lambda: bridge.runtime.node.count_publishers("/comes_and_goes") == 0, 10, "the node gone from the graph")
    finally:
        client.close()


def test_subscribed_before_the_robot_is_up(bridge: GenericBridge, make_rclpy_node: Any) -> None:
    """A browser subscribes while nothing publishes; a best-effort sensor and a latched topic appear later
    (the robot starting, or restarting): the bridge matches its subscriptions to them again."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data
    from std_msgs.msg import String

    client = bridge.control_client()
    try:
        sensor: list[dict[str, Any]] = []
        latched: list[dict[str, Any]] = []
        roslibpy.Topic(client, "/late/sensor", "std_msgs/String").subscribe(sensor.append)
        roslibpy.Topic(client, "/late/static", "std_msgs/String").subscribe(latched.append)
        time.sleep(0.5)  # subscribed (reliable, volatile) before any publisher exists
        node = make_rclpy_node("late_robot")
        static = node.node.create_publisher(String, "/late/static", QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        static.publish(String(data="description"))  # once, as robot_state_publisher does
        best_effort = node.node.create_publisher(String, "/late/sensor", qos_profile_sensor_data)
        deadline = time.monotonic() + 10
        while not sensor and time.monotonic() < deadline:
            best_effort.publish(String(data="frame"))
            time.sleep(0.05)
        assert sensor, "no frames from a best-effort publisher that appeared after the subscribe"
        wait_until(lambda: latched, 10, "the latched message of a publisher that appeared after the subscribe")
        assert latched[0] == {"data": "description"}
    finally:
        client.close()


def test_a_type_other_than_the_graphs_and_invalid_names(bridge: GenericBridge, rclpy_node: Probe) -> None:
    from std_msgs.msg import String

    rclpy_node.node.create_publisher(String, "/typed", 10)
    wait_until(lambda: bridge.runtime.node.count_publishers("/typed") > 0, 10, "the String publisher discovered")
    with connect(bridge.url) as ws:
        auth_raw(ws)
        ws.send(json.dumps({"op": "subscribe", "id": "s", "topic": "/typed", "type": "sensor_msgs/JointState"}))
        assert "is of type std_msgs/msg/String on the ROS 2 graph" in recv_until(ws, lambda m: m.get("id") == "s")["msg"]
        ws.send(json.dumps({"op": "advertise", "id": "a", "topic": "/typed", "type": "std_msgs/Int32"}))
        assert "is of type std_msgs/msg/String on the ROS 2 graph" in recv_until(ws, lambda m: m.get("id") == "a")["msg"]
        ws.send(json.dumps({"op": "advertise", "id": "bad", "topic": "/bad name", "type": "std_msgs/String"}))
        reply = recv_until(ws, lambda m: m.get("id") == "bad")
        assert reply["level"] == "error" and "/bad name" in reply["msg"]
        ws.send(json.dumps({"op": "call_service", "id": "c", "service": "/bad name", "type": "std_srvs/Trigger"}))
        assert recv_until(ws, lambda m: m.get("id") == "c" and m["op"] == "service_response")["result"] is False
        ws.send(json.dumps({"op": "subscribe", "id": "ok", "topic": "/typed"}))  # the graph's type, none given
        ws.send(json.dumps({"op": "call_service", "id": "alive", "service": "/rosapi/topic_type", "args": ["/typed"]}))
        assert recv_until(ws, lambda m: m.get("id") == "alive")["values"] == {"type": "std_msgs/msg/String"}
