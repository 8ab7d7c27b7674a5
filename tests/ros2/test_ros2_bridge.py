"""roslibpy clients through the ``--ros2`` bridge's generic layer to plain rclpy nodes and back, on real DDS."""

from __future__ import annotations

import base64
import json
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
    bridge = GenericBridge()
    yield bridge
    bridge.close()


@pytest.fixture()
def ros(bridge: GenericBridge) -> Iterator[roslibpy.Ros]:
    client = bridge.control_client()
    yield client
    client.close()


def _listen(node: Probe, cls: Any, topic: str, qos: Any = 10) -> list[Any]:
    received: list[Any] = []
    node.node.create_subscription(cls, topic, received.append, qos)
    return received


def _publish_until(publisher: Any, message: Any, done: Any, what: str, timeout: float = 10) -> None:
    """Publish every 50 ms until ``done()``: discovery of a new participant takes a moment."""
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        publisher.publish(message)
        time.sleep(0.05)
    assert done(), f"timed out after {timeout:.0f} s waiting for {what}"


def test_string_both_ways(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    from std_msgs.msg import String

    got: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/chatter", "std_msgs/String").subscribe(got.append)
    publisher = rclpy_node.node.create_publisher(String, "/chatter", 10)
    _publish_until(publisher, String(data="hello from rclpy"), lambda: got, "/chatter through the bridge")
    assert got[0] == {"data": "hello from rclpy"}

    heard = _listen(rclpy_node, String, "/from_browser")
    topic = roslibpy.Topic(ros, "/from_browser", "std_msgs/msg/String")
    topic.advertise()
    wait_until(lambda: rclpy_node.node.count_publishers("/from_browser") > 0, 10, "the bridge's publisher on DDS")
    _publish_until(topic, roslibpy.Message({"data": "hello from the browser"}), lambda: heard, "the browser's message")
    assert heard[0].data == "hello from the browser"


def test_joint_state_arrays_and_stamp_both_ways(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Header

    got: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/joint_states_test", "sensor_msgs/JointState").subscribe(got.append)
    publisher = rclpy_node.node.create_publisher(JointState, "/joint_states_test", 10)
    message = JointState(header=Header(stamp=Time(sec=1765000000, nanosec=123456789), frame_id="base_link"),
                         name=["a", "b"], position=[0.5, -1.25], velocity=[0.0, 2.0], effort=[])
    _publish_until(publisher, message, lambda: got, "/joint_states_test through the bridge")
    assert got[0] == {"header": {"stamp": {"sec": 1765000000, "nanosec": 123456789}, "frame_id": "base_link"},
                      "name": ["a", "b"], "position": [0.5, -1.25], "velocity": [0.0, 2.0], "effort": []}

    heard = _listen(rclpy_node, JointState, "/joint_goal_test")
    topic = roslibpy.Topic(ros, "/joint_goal_test", "sensor_msgs/JointState")
    topic.advertise()
    # a ROS 1 style stamp (secs/nsecs) and Header.seq, as roslibjs programs written for ROS 1 send them
    msg = {"header": {"seq": 4, "stamp": {"secs": 7, "nsecs": 9}, "frame_id": "x"}, "name": ["j"], "position": [3]}
    _publish_until(topic, roslibpy.Message(msg), lambda: heard, "the browser's JointState")
    assert heard[0].header.stamp.sec == 7 and heard[0].header.stamp.nanosec == 9
    assert list(heard[0].name) == ["j"] and list(heard[0].position) == [3.0]


def test_compressed_image_bytes_as_base64(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    from sensor_msgs.msg import CompressedImage

    jpeg = bytes(range(256)) * 40
    got: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/camera/compressed", "sensor_msgs/CompressedImage").subscribe(got.append)
    publisher = rclpy_node.node.create_publisher(CompressedImage, "/camera/compressed", 10)
    _publish_until(publisher, CompressedImage(format="jpeg", data=jpeg), lambda: got, "the image through the bridge")
    assert got[0]["format"] == "jpeg" and base64.b64decode(got[0]["data"]) == jpeg

    heard = _listen(rclpy_node, CompressedImage, "/camera/from_browser")
    topic = roslibpy.Topic(ros, "/camera/from_browser", "sensor_msgs/CompressedImage")
    topic.advertise()
    _publish_until(topic, roslibpy.Message({"format": "png", "data": base64.b64encode(b"\x89PNG\x00\xff").decode()}),
                   lambda: heard, "the browser's image")
    assert bytes(heard[0].data) == b"\x89PNG\x00\xff"


def test_nested_pose_stamped_from_the_browser(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    from geometry_msgs.msg import PoseStamped

    heard = _listen(rclpy_node, PoseStamped, "/l_arm_pose_goal_test")
    topic = roslibpy.Topic(ros, "/l_arm_pose_goal_test", "geometry_msgs/PoseStamped")
    topic.advertise()
    goal = {"header": {"frame_id": "base_link"},
            "pose": {"position": {"x": 0.5, "y": 0.1, "z": 0.8}, "orientation": {"x": 0, "y": 0.7071, "z": 0, "w": 0.7071}}}
    _publish_until(topic, roslibpy.Message(goal), lambda: heard, "the pose goal")
    pose = heard[0].pose
    assert (pose.position.x, pose.position.y, pose.position.z) == (0.5, 0.1, 0.8)
    assert pose.orientation.w == pytest.approx(0.7071) and heard[0].header.frame_id == "base_link"


def test_service_called_from_roslibpy_answered_by_rclpy(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    from std_srvs.srv import SetBool

    def answer(request: Any, response: Any) -> Any:
        response.success = not request.data
        response.message = f"got {request.data}"
        return response

    rclpy_node.node.create_service(SetBool, "/plain/set_bool", answer)
    wait_until(lambda: "/plain/set_bool" in dict(bridge.runtime.node.get_service_names_and_types()), 10, "the service discovered")
    result = roslibpy.Service(ros, "/plain/set_bool", "std_srvs/SetBool").call(roslibpy.ServiceRequest({"data": True}), timeout=10)
    assert result == {"success": False, "message": "got True"}
    # args as a list, in the request's field order (roslibpy's Service only sends objects)
    positional = ros.call_sync_service(roslibpy.Message({"op": "call_service", "id": "list-args", "service": "/plain/set_bool",
                                                         "args": [False]}), 10)
    assert positional["result"] == {"success": True, "message": "got False"}, positional


def test_service_advertised_by_roslibpy_called_by_rclpy(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    from std_srvs.srv import SetBool

    def handler(request: dict[str, Any], response: dict[str, Any]) -> bool:
        response["success"] = bool(request["data"])
        response["message"] = "answered by the browser"
        return True

    service = roslibpy.Service(ros, "/browser/set_bool", "std_srvs/SetBool")
    service.advertise(handler)
    client = rclpy_node.node.create_client(SetBool, "/browser/set_bool")
    assert client.wait_for_service(timeout_sec=10), "the browser's service on DDS"
    future = client.call_async(SetBool.Request(data=True))
    wait_until(future.done, 10, "the browser's answer to an rclpy client")
    assert future.result().success is True and future.result().message == "answered by the browser"
    service.unadvertise()
    wait_until(lambda: not client.service_is_ready(), 10, "the service gone from DDS once unadvertised")


def test_transient_local_latching_both_ways(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from std_msgs.msg import String

    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    publisher = rclpy_node.node.create_publisher(String, "/static_test", latched)
    publisher.publish(String(data="published once, before anyone listened"))
    # the bridge must see the publisher's QoS to subscribe transient-local
    wait_until(lambda: bridge.runtime.node.count_publishers("/static_test") > 0, 10, "the latched publisher discovered")
    got: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/static_test", "std_msgs/String").subscribe(got.append)
    wait_until(lambda: got, 10, "the latched message delivered to a late subscriber")
    assert got == [{"data": "published once, before anyone listened"}]
    watcher = bridge.watch_client()  # a second, later listener of the shared DDS subscription
    try:
        watched: list[dict[str, Any]] = []
        roslibpy.Topic(watcher, "/static_test", "std_msgs/String").subscribe(watched.append)
        wait_until(lambda: watched, 10, "the latched message for a second client of the shared subscription")
    finally:
        watcher.close()

    topic = roslibpy.Topic(ros, "/browser_latched", "std_msgs/String", latch=True)
    topic.advertise()
    wait_until(lambda: rclpy_node.node.count_publishers("/browser_latched") > 0, 10, "the browser's latched publisher")
    topic.publish(roslibpy.Message({"data": "latched by the browser"}))
    time.sleep(0.3)
    heard = _listen(rclpy_node, String, "/browser_latched", latched)  # subscribes after the publish
    wait_until(lambda: heard, 10, "the browser's latched message for a late transient-local subscriber")
    assert heard[0].data == "latched by the browser"


def test_best_effort_sensor_topic(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CompressedImage

    publisher = rclpy_node.node.create_publisher(CompressedImage, "/sensor_best_effort", qos_profile_sensor_data)
    wait_until(lambda: bridge.runtime.node.count_publishers("/sensor_best_effort") > 0, 10, "the sensor publisher discovered")
    got: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/sensor_best_effort", "sensor_msgs/CompressedImage").subscribe(got.append)
    # a reliable subscription would never match a best-effort publisher: frames arriving shows the QoS matched
    _publish_until(publisher, CompressedImage(format="jpeg", data=b"\xff\xd8"), lambda: len(got) >= 3, "best-effort frames")


def test_rosapi_lists_the_graph_and_the_bridge(bridge: GenericBridge, ros: roslibpy.Ros, make_rclpy_node: Any) -> None:
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    node = make_rclpy_node("rosapi_probe")
    node.node.create_publisher(String, "/probe/topic", 10)
    node.node.create_service(Trigger, "/probe/trigger", lambda request, response: response)
    wait_until(lambda: "/probe/topic" in ros.get_topics(), 10, "/probe/topic in /rosapi/topics")
    topics = ros.get_topics()
    assert LOCAL_TOPIC in topics  # the bridge's own topics beside the graph's
    assert ros.get_topic_type("/probe/topic") == "std_msgs/msg/String"
    assert "/probe/topic" in ros.get_topics_for_type("std_msgs/String")
    wait_until(lambda: "/probe/trigger" in ros.get_services(), 10, "/probe/trigger in /rosapi/services")
    assert ros.get_service_type("/probe/trigger") == "std_srvs/srv/Trigger"
    assert "/rosapi/topics" in ros.get_services()
    wait_until(lambda: {"/rosapi_probe", "/crowdgrasp_bridge_generic"} <= set(ros.get_nodes()), 10, "the nodes in /rosapi/nodes")
    publishers = roslibpy.Service(ros, "/rosapi/publishers", "rosapi/Publishers").call(
        roslibpy.ServiceRequest({"topic": "/probe/topic"}), timeout=10)
    assert publishers["publishers"] == ["/rosapi_probe"]


def test_watch_clients_cannot_publish_or_call_control_services(bridge: GenericBridge, rclpy_node: Probe) -> None:
    from std_srvs.srv import Trigger

    called: list[bool] = []

    def trigger(request: Any, response: Any) -> Any:
        called.append(True)
        response.success = True
        return response

    rclpy_node.node.create_service(Trigger, "/plain/trigger", trigger)
    with connect(bridge.url) as ws:
        auth_raw(ws, "watch")
        ws.send(json.dumps({"op": "advertise", "id": "a1", "topic": "/watch_pub", "type": "std_msgs/String"}))
        reply = recv_until(ws, lambda m: m.get("id") == "a1")
        assert reply["op"] == "status" and "may only watch" in reply["msg"]
        ws.send(json.dumps({"op": "publish", "id": "p1", "topic": "/watch_pub", "msg": {"data": "x"}}))
        assert "may only watch" in recv_until(ws, lambda m: m.get("id") == "p1")["msg"]
        ws.send(json.dumps({"op": "advertise_service", "id": "s1", "service": "/watch_srv", "type": "std_srvs/Trigger"}))
        assert "may only watch" in recv_until(ws, lambda m: m.get("id") == "s1")["msg"]
        ws.send(json.dumps({"op": "call_service", "id": "c1", "service": "/plain/trigger"}))
        reply = recv_until(ws, lambda m: m.get("id") == "c1")
        assert reply["result"] is False and "may only watch" in reply["values"]
        ws.send(json.dumps({"op": "call_service", "id": "r1", "service": "/rosapi/topics"}))
        assert recv_until(ws, lambda m: m.get("id") == "r1")["result"] is True  # read-only: allowed
    assert not called
    assert bridge.runtime.node.count_publishers("/watch_pub") == 0


def test_bridge_local_topics_stay_local(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    """The recorder's topics are served from the LocalGraph, never put onto DDS."""
    got: list[dict[str, Any]] = []
    roslibpy.Topic(ros, LOCAL_TOPIC, "std_msgs/String").subscribe(got.append)
    time.sleep(0.3)
    bridge.publish_local("captured")
    wait_until(lambda: got, 5, "the local grasp event")
    assert got == [{"data": "captured"}]
    assert rclpy_node.node.count_publishers(LOCAL_TOPIC) == 0


def test_a_relative_topic_name(bridge: GenericBridge, ros: roslibpy.Ros, rclpy_node: Probe) -> None:
    """``chatter`` resolves to ``/chatter`` on the graph, and the client's frames keep the name it used."""
    from std_msgs.msg import String

    got: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "relative_chatter", "std_msgs/String").subscribe(got.append)
    publisher = rclpy_node.node.create_publisher(String, "/relative_chatter", 10)
    _publish_until(publisher, String(data="relative"), lambda: got, "a relative subscription's messages")
    assert got[0] == {"data": "relative"}


def test_a_slow_service_does_not_hold_up_the_callers_publishes(bridge: GenericBridge, ros: roslibpy.Ros,
                                                                make_rclpy_node: Any) -> None:
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    server = make_rclpy_node("slow_server")

    def slow(request: Any, response: Any) -> Any:
        time.sleep(1.5)
        response.success = True
        return response

    server.node.create_service(Trigger, "/slow/trigger", slow)
    listener = make_rclpy_node("slow_listener")
    heard: list[float] = []
    listener.node.create_subscription(String, "/slow/chatter", lambda m: heard.append(time.monotonic()), 10)
    wait_until(lambda: "/slow/trigger" in dict(bridge.runtime.node.get_service_names_and_types()), 10, "the slow service")
    talker = roslibpy.Topic(ros, "/slow/chatter", "std_msgs/String")
    talker.advertise()
    _publish_until(talker, roslibpy.Message({"data": "warm up"}), lambda: heard, "the talker's first message")
    service = roslibpy.Service(ros, "/slow/trigger", "std_srvs/Trigger")
    # one call through first: under load the server's answer can be lost while its response writer has
    # not yet matched the bridge's new client (DDS discovery; seen at load 10), which is not what this tests
    for attempt in range(3):
        try:
            service.call(roslibpy.ServiceRequest({}), timeout=20)
            break
        except Exception:  # noqa: BLE001 - roslibpy raises its own errors for a failed or timed-out call
            if attempt == 2:
                raise
    answered: list[float] = []
    service.call(
        roslibpy.ServiceRequest({}), callback=lambda result: answered.append(time.monotonic()))
    time.sleep(0.2)
    sent = time.monotonic()
    count = len(heard)
    talker.publish(roslibpy.Message({"data": "while the call is under way"}))
    wait_until(lambda: len(heard) > count, 5, "the publish made while the call was under way")
    wait_until(lambda: answered, 10, "the slow service's answer")
    assert heard[count] < answered[0] and heard[count] - sent < 1.0
