"""The rosbridge protocol server, driven by roslibpy and by a raw websocket client."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import roslibpy
from bridge_helpers import ROBOT_ID, SECRET, LoopThread, grant, recv_json, recv_until, roslibpy_client, wait_for
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from robot_bridge.graph import LocalGraph, ServiceFailure
from robot_bridge.server import RosbridgeServer

pytestmark = pytest.mark.timeout(60)


class Fixture:
    def __init__(self, loop: LoopThread, graph: LocalGraph, server: RosbridgeServer, port: int) -> None:
        self.loop, self.graph, self.server, self.port = loop, graph, server, port
        self.url = f"ws://127.0.0.1:{port}"
        self.goals: list[dict[str, Any]] = []
        self.subscriber_counts: list[int] = []

    def publish(self, topic: str, msg: dict[str, Any]) -> None:
        self.loop.call(lambda: self.graph.publish(topic, msg))


@pytest.fixture()
def bridge() -> Iterator[Fixture]:
    loop = LoopThread()
    graph = LocalGraph()
    server = RosbridgeServer(graph, ROBOT_ID, SECRET)
    port = loop.run(server.start("127.0.0.1", 0))
    fixture = Fixture(loop, graph, server, port)

    def on_goal(msg: dict[str, Any], client: Any) -> None:
        if not isinstance(msg.get("data"), str):
            raise ValueError("'data' must be a string")
        fixture.goals.append(msg)

    async def add(args: dict[str, Any], client: Any) -> dict[str, Any]:
        if not isinstance(args.get("a"), int):
            raise ServiceFailure("a must be an integer")
        return {"sum": args["a"] + args.get("b", 0)}

    graph.add_topic("/chatter", "std_msgs/String", robot_publishes=True, on_subscribers=fixture.subscriber_counts.append)
    graph.add_topic("/goal", "std_msgs/String", on_publish=on_goal)
    graph.add_service("/add", "crowdgrasp/Add", add, request_fields=("a", "b"))
    yield fixture
    loop.run(server.close())
    loop.close()


@pytest.fixture()
def ros_client(bridge: Fixture) -> Iterator[roslibpy.Ros]:
    ros = roslibpy_client(bridge.port, grant("control"), lambda: bridge.server.controller is not None)
    yield ros
    ros.close()


def test_roslibpy_authenticates_lists_topics_and_services(bridge: Fixture, ros_client: roslibpy.Ros) -> None:
    assert wait_for(lambda: bridge.server.controller is not None)
    topics = ros_client.get_topics()
    assert "/chatter" in topics and "/goal" in topics
    assert ros_client.get_topic_type("/chatter") == "std_msgs/String"
    assert "/add" in ros_client.get_services() and "/rosapi/topics" in ros_client.get_services()


def test_subscribe_publish_and_services(bridge: Fixture, ros_client: roslibpy.Ros) -> None:
    received: list[dict[str, Any]] = []
    listener = roslibpy.Topic(ros_client, "/chatter", "std_msgs/String")
    listener.subscribe(received.append)
    assert wait_for(lambda: bridge.subscriber_counts == [1])
    bridge.publish("/chatter", {"data": "hello"})
    assert wait_for(lambda: received == [{"data": "hello"}])

    talker = roslibpy.Topic(ros_client, "/goal", "std_msgs/String")
    talker.publish(roslibpy.Message({"data": "go"}))
    assert wait_for(lambda: bridge.goals == [{"data": "go"}])

    service = roslibpy.Service(ros_client, "/add", "crowdgrasp/Add")
    assert service.call(roslibpy.ServiceRequest({"a": 2, "b": 3}), timeout=5)["sum"] == 5
    with pytest.raises(roslibpy.core.ServiceException):
        service.call(roslibpy.ServiceRequest({"a": "x"}), timeout=5)
    listener.unsubscribe()
    assert wait_for(lambda: bridge.subscriber_counts == [1, 0])


def test_relays_client_topics_and_services(bridge: Fixture, ros_client: roslibpy.Ros) -> None:
    """A client-advertised topic and service reach another client, as with rosbridge_server."""
    provider = roslibpy.Service(ros_client, "/echo", "std_srvs/Trigger")
    provider.advertise(lambda request, response: response.update({"success": True, "message": "pong"}) or True)
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("watch")))
        ws.send(json.dumps({"op": "subscribe", "id": "s1", "topic": "/relay", "type": "std_msgs/String"}))
        assert wait_for(lambda: "/echo" in bridge.graph.services)
        ws.send(json.dumps({"op": "call_service", "id": "c1", "service": "/rosapi/services", "args": []}))
        reply = recv_until(ws, lambda m: m.get("id") == "c1")
        assert "/echo" in reply["values"]["services"]
        talker = roslibpy.Topic(ros_client, "/relay", "std_msgs/String")
        talker.publish(roslibpy.Message({"data": "relayed"}))
        message = recv_until(ws, lambda m: m.get("op") == "publish")
        assert message == {"op": "publish", "topic": "/relay", "msg": {"data": "relayed"}}
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("control", rand="other", end_in=900)))  # another session: robot busy
        assert "robot busy" in recv_until(ws, lambda m: m.get("op") == "status")["msg"]


def _refused(url: str, first: dict[str, Any]) -> str:
    with connect(url, open_timeout=5) as ws:
        ws.send(json.dumps(first))
        status = recv_json(ws)
        assert status["op"] == "status" and status["level"] == "error"
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
        return status["msg"]


def test_refuses_everything_before_a_valid_auth(bridge: Fixture) -> None:
    assert "not authenticated" in _refused(bridge.url, {"op": "subscribe", "id": "x", "topic": "/chatter"})
    forged = grant()
    forged["mac"] = forged["mac"][:-1] + ("0" if forged["mac"][-1] != "0" else "1")
    assert "does not verify" in _refused(bridge.url, forged)
    assert "does not verify" in _refused(bridge.url, grant(secret="wrongsecretwrong"))
    assert "ended" in _refused(bridge.url, grant(end_in=-5, t_offset=-600))
    assert "future" in _refused(bridge.url, grant(t_offset=120, end_in=600))
    assert "robot:" in _refused(bridge.url, grant(robot_id="another-robot"))
    assert "level" in _refused(bridge.url, grant(level="admin"))


def test_accepts_an_old_mac_within_the_session(bridge: Fixture) -> None:
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant(t_offset=-900, end_in=60)))
        ws.send(json.dumps({"op": "call_service", "id": 7, "service": "rosapi/topics"}))
        reply = recv_json(ws)
        assert reply["id"] == 7 and reply["result"] is True


def test_session_end_revokes_control(bridge: Fixture) -> None:
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant(end_in=2)))
        assert wait_for(lambda: bridge.server.controller is not None)
        status = recv_json(ws, timeout=6)
        assert status["op"] == "status" and "session ended" in status["msg"] and "control revoked" in status["msg"]
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
    assert bridge.server.controller is None


def test_bad_ops_get_status_errors_with_ids(bridge: Fixture) -> None:
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant()))
        cases = [
            ({"op": "fly", "id": "a"}, "Unknown operation"),
            ({"op": "publish", "id": "b", "topic": "/goal", "msg": {"data": "x"}}, "not advertised"),
            ({"op": "subscribe", "id": "c", "topic": "/chatter", "type": "sensor_msgs/Image"}, "type"),
            ({"op": "subscribe", "id": "d", "topic": "/chatter", "throttle_rate": 1.5}, "integers"),
            ({"op": "advertise", "id": "e", "topic": "/chatter", "type": "std_msgs/String"}, "robot only"),
            ({"op": "subscribe", "id": "f"}, "topic"),
        ]
        for message, text in cases:
            ws.send(json.dumps(message))
            status = recv_json(ws)
            assert status["op"] == "status" and status["id"] == message["id"] and text in status["msg"], status
        ws.send(json.dumps({"op": "advertise", "id": "g", "topic": "/goal", "type": "std_msgs/String"}))
        ws.send(json.dumps({"op": "publish", "id": "h", "topic": "/goal", "msg": {"data": 3}}))
        assert recv_json(ws)["id"] == "h"
        ws.send("{not json")
        assert "malformed JSON" in recv_json(ws)["msg"]
        ws.send(json.dumps({"op": "call_service", "id": "i", "service": "/nope"}))
        reply = recv_json(ws)
        assert reply["op"] == "service_response" and reply["result"] is False and reply["id"] == "i"
        ws.send(json.dumps({"op": "call_service", "id": "j", "service": "/add", "args": [4, 5]}))
        assert recv_json(ws)["values"] == {"sum": 9}
    assert bridge.goals == []


def test_watchers_are_read_only(bridge: Fixture) -> None:
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("watch")))
        ws.send(json.dumps({"op": "advertise", "id": "a", "topic": "/goal", "type": "std_msgs/String"}))
        assert "only watch" in recv_json(ws)["msg"]
        ws.send(json.dumps({"op": "call_service", "id": "b", "service": "/add", "args": {"a": 1}}))
        assert recv_json(ws)["result"] is False


@pytest.mark.slow
def test_a_client_that_never_reads_does_not_stall_others(bridge: Fixture) -> None:
    stalled = connect(bridge.url, open_timeout=5)
    stalled.send(json.dumps(grant("watch")))
    stalled.send(json.dumps({"op": "subscribe", "id": "s", "topic": "/chatter"}))
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("watch")))
        ws.send(json.dumps({"op": "subscribe", "id": "s", "topic": "/chatter", "queue_length": 1000}))
        assert wait_for(lambda: bridge.graph.subscriber_count("/chatter") == 2)
        payload = "x" * 100_000
        started = time.monotonic()
        for n in range(300):  # 30 MB for the client that never reads
            bridge.publish("/chatter", {"data": payload, "n": n})
        assert time.monotonic() - started < 5
        last = -1
        deadline = time.monotonic() + 20
        while last < 299 and time.monotonic() < deadline:
            last = recv_json(ws)["msg"]["n"]
        assert last == 299
        stalled_client = next(c for c in bridge.server.clients if "/chatter" in c.subscriptions and c.subscriptions["/chatter"].dropped)
        assert len(stalled_client.subscriptions["/chatter"].pending) <= 4
    stalled.close()


def test_throttle_rate_drops_messages(bridge: Fixture) -> None:
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("watch")))
        ws.send(json.dumps({"op": "subscribe", "id": "s", "topic": "/chatter", "throttle_rate": 200}))
        assert wait_for(lambda: bridge.graph.subscriber_count("/chatter") == 1)
        stop = threading.Event()

        def talk() -> None:
            while not stop.is_set():
                bridge.publish("/chatter", {"data": "tick"})
                time.sleep(0.01)

        talker = threading.Thread(target=talk)
        talker.start()
        count, deadline = 0, time.monotonic() + 1.0
        try:
            while time.monotonic() < deadline:
                try:
                    recv_json(ws, timeout=max(deadline - time.monotonic(), 0.01))
                    count += 1
                except TimeoutError:
                    break
        finally:
            stop.set()
            talker.join()
        assert 3 <= count <= 7


def test_the_same_session_reconnecting_takes_over_control(bridge: Fixture) -> None:
    auth = grant("control", rand="session-1")
    first = connect(bridge.url, open_timeout=5)
    first.send(json.dumps(auth))
    assert wait_for(lambda: bridge.server.controller is not None)
    with connect(bridge.url, open_timeout=5) as second:
        fresh = grant("control", rand="session-1-again")  # a browser reload with a fresh MAC for the same session
        assert (fresh["end"], fresh["client"]) == (auth["end"], auth["client"])
        second.send(json.dumps(fresh))
        assert "taken over" in recv_json(first)["msg"]
        with pytest.raises(ConnectionClosed):
            first.recv(timeout=5)
        second.send(json.dumps({"op": "set_level", "level": "none"}))
        second.send(json.dumps({"op": "fly", "id": "quiet"}))  # status suppressed at level none
        second.send(json.dumps({"op": "call_service", "id": "x", "service": "/rosapi/services"}))
        assert recv_json(second)["id"] == "x"
    first.close()


def test_client_topics_are_bounded_and_forgotten(bridge: Fixture) -> None:
    with connect(bridge.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant()))
        for n in range(257):
            ws.send(json.dumps({"op": "subscribe", "id": f"s{n}", "topic": f"/junk/{n}", "type": "std_msgs/String"}))
        status = recv_until(ws, lambda m: m.get("level") == "error", timeout=10)
        assert status["id"] == "s256" and "at most" in status["msg"]
        assert len([t for t in bridge.graph.topics if t.startswith("/junk/")]) == 256
    assert wait_for(lambda: not any(t.startswith("/junk/") for t in bridge.graph.topics))


# -- hostile clients: what the product's Bridge sets (an allow-list, an auth deadline) ---------------
@pytest.fixture()
def strict() -> Iterator[Fixture]:
    """A server with a controller topic allow-list (as ``Bridge`` always has) and a short auth deadline."""
    loop = LoopThread()
    graph = LocalGraph()
    server = RosbridgeServer(graph, ROBOT_ID, SECRET, auth_timeout_s=0.5, publish_topics=("/goal", "/relay/*"))
    fixture = Fixture(loop, graph, server, loop.run(server.start("127.0.0.1", 0)))
    graph.add_topic("/goal", "std_msgs/String", on_publish=lambda msg, client: fixture.goals.append(msg))
    yield fixture
    loop.run(server.close())
    loop.close()


def _closed_with(ws: Any, timeout: float = 5.0) -> int | None:
    """Read until the server closes; the close code it sent."""
    with pytest.raises(ConnectionClosed) as closed:
        while True:
            ws.recv(timeout=timeout)
    return closed.value.rcvd.code if closed.value.rcvd is not None else None


def _auth_text(**replace: str) -> str:
    """A valid auth op as JSON text, with some fields replaced by raw JSON (so lone surrogates survive)."""
    fields = {k: json.dumps(v) for k, v in grant().items()}
    fields.update(replace)
    return "{" + ",".join(f'"{k}":{v}' for k, v in fields.items()) + "}"


@pytest.mark.parametrize("frame", [
    _auth_text(rand='"ab\\ud800cd"'),  # a lone surrogate: no hash takes it
    _auth_text(mac='"\\udfff"'),
    _auth_text(rand='{"nested": {"deeper": [1, {"x": null}]}}'),
    _auth_text(client='"' + "x" * 2_000_000 + '"'),
    _auth_text(t='{"secs": {"secs": 1}}'),
    _auth_text(end="1" + "0" * 400),
    _auth_text(level='["control"]'),
    _auth_text(level='"\\ud800' + "é" * 500 + '"'),  # echoed in the refusal: cut short, ASCII
    _auth_text(id='{"a": [1, 2]}', mac='"0"'),
    '{"op": "\\ud800\\udc00\\ud800"}',  # not auth, named in the refusal and the close reason
    '{"op": "auth"}',
    '{"op": "auth", "rand": ' + "[" * 200_000 + "]" * 200_000 + "}",  # deeper than the JSON parser recurses
], ids=["surrogate-rand", "surrogate-mac", "nested-rand", "huge-client", "nested-t", "huge-end", "list-level",
        "surrogate-level", "object-id", "surrogate-op", "no-fields", "deeply-nested"])
def test_any_auth_payload_gets_a_status_and_a_policy_close(strict: Fixture, frame: str) -> None:
    with connect(strict.url, open_timeout=5, max_size=None) as ws:
        ws.send(frame)
        status = recv_json(ws)
        assert status["op"] == "status" and status["level"] == "error", status
        assert status["msg"].isascii() and len(status["msg"]) < 300, status
        assert _closed_with(ws) == 1008  # a refusal, never 1011 (a crashed handler)
    assert strict.server.controller is None and wait_for(lambda: not strict.server.clients)


def test_a_socket_that_never_authenticates_is_closed(strict: Fixture) -> None:
    with connect(strict.url, open_timeout=5) as idle, connect(strict.url, open_timeout=5) as chatty:
        chatty.send("{not json")  # frames that are not ops do not hold the deadline off
        assert "malformed JSON" in recv_json(chatty)["msg"]
        for ws in (idle, chatty):
            status = recv_json(ws)
            assert "no 'auth' op within 0.5 s" in status["msg"], status
            assert _closed_with(ws) == 1008
    with connect(strict.url, open_timeout=5) as prompt:
        prompt.send(json.dumps(grant()))
        time.sleep(1.0)  # past the deadline: an authenticated socket stays
        prompt.send(json.dumps({"op": "call_service", "id": "x", "service": "/rosapi/topics"}))
        assert recv_json(prompt)["id"] == "x"


def test_a_controller_publishes_only_allowed_topics(strict: Fixture) -> None:
    with connect(strict.url, open_timeout=5) as watcher, connect(strict.url, open_timeout=5) as controller:
        watcher.send(json.dumps(grant("watch")))
        for topic in ("/cmd_vel", "/rosout", "/relay/chatter"):
            watcher.send(json.dumps({"op": "subscribe", "id": topic, "topic": topic, "type": "std_msgs/String"}))
        controller.send(json.dumps(grant("control")))
        assert wait_for(lambda: strict.server.controller is not None)
        refused = [
            {"op": "advertise", "id": "a", "topic": "/cmd_vel", "type": "geometry_msgs/Twist"},
            {"op": "publish", "id": "b", "topic": "/rosout", "msg": {"data": "hi"}},
            {"op": "advertise", "id": "c", "topic": "cmd_vel", "type": "std_msgs/String"},  # relative: /cmd_vel
            {"op": "advertise", "id": "d", "topic": "/relay", "type": "std_msgs/String"},
        ]
        for op in refused:
            controller.send(json.dumps(op))
            status = recv_json(controller)
            assert status["id"] == op["id"] and "is not a topic this robot's interface takes" in status["msg"], status
            assert "/goal, /relay/*" in status["msg"]
        controller.send(json.dumps({"op": "advertise", "id": "e", "topic": "/relay/chatter", "type": "std_msgs/String"}))
        controller.send(json.dumps({"op": "publish", "id": "f", "topic": "/relay/chatter", "msg": {"data": "relayed"}}))
        controller.send(json.dumps({"op": "advertise", "id": "g", "topic": "/goal", "type": "std_msgs/String"}))
        controller.send(json.dumps({"op": "publish", "id": "h", "topic": "/goal", "msg": {"data": "go"}}))
        relayed = recv_json(watcher)
        assert relayed == {"op": "publish", "topic": "/relay/chatter", "msg": {"data": "relayed"}}
        assert wait_for(lambda: strict.goals == [{"data": "go"}])
        with pytest.raises(TimeoutError):
            recv_json(watcher, timeout=0.3)  # nothing on /cmd_vel or /rosout
