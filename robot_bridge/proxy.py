"""kind=ros: the bridge's protocol server in front of a robot's own rosbridge_server.

One upstream connection (``UpstreamLink``) carries every client: subscriptions are shared per topic
and fanned out to each client's bounded queues, service calls get fresh ids and are mapped back.
The bridge checks the MAC and the session window, which gives ROS 2's rosbridge (no rosauth) the
authentication it lacks. Bridge-local topics and services (grasp events, labels) are served here.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import secrets
import time
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
from websockets.asyncio.client import ClientConnection as UpstreamSocket
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from robot_bridge.auth import compute_mac
from robot_bridge.config import TopicNames
from robot_bridge.connection import ClientConnection, Subscription
from robot_bridge.graph import LocalGraph, normalise_name
from robot_bridge.messages import read_point_cloud2, stamp_seconds
from robot_bridge.perception import transform_points
from robot_bridge.recorder import ArmObservation, Capture
from robot_bridge.tf import TfBuffer

log = logging.getLogger(__name__)

Listener = Callable[[str, dict[str, Any]], None]  # (raw publish frame, decoded message)


class UpstreamLink:
    """A self-healing rosbridge client connection, shared by everything in the bridge."""

    def __init__(self, url: str, secret: str | None = None, robot_id: str = "", reconnect_max_s: float = 10.0) -> None:
        self.url = url
        self.secret = secret
        self.robot_id = robot_id
        self.reconnect_max_s = reconnect_max_s
        self.connected = asyncio.Event()
        self._socket: UpstreamSocket | None = None
        self._task: asyncio.Task[None] | None = None
        self._ids = itertools.count(1)
        self._subscriptions: dict[str, tuple[str | None, set[Listener]]] = {}
        self._advertised: dict[str, tuple[str, int]] = {}  # topic -> (type, reference count)
        self._services: dict[str, tuple[str, Callable[[dict[str, Any]], Coroutine[Any, Any, None]]]] = {}
        self._calls: dict[str, asyncio.Future[tuple[bool, Any]]] = {}

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="upstream-link")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - shutting down
                pass
        if self._socket is not None:
            await self._socket.close()

    async def _run(self) -> None:
        delay = 0.5
        while True:
            try:
                async with connect(self.url, max_size=64 * 1024 * 1024, open_timeout=10, compression=None) as socket:
                    self._socket = socket
                    await self._handshake(socket)
                    self.connected.set()
                    delay = 0.5
                    log.info("upstream rosbridge %s connected", self.url)
                    async for frame in socket:
                        if isinstance(frame, str):
                            self._receive(frame)
            except (OSError, ConnectionClosed, InvalidHandshake, InvalidURI, TimeoutError) as exc:
                log.warning("upstream rosbridge %s: %s; reconnecting in %.1f s", self.url, exc, delay)
            finally:
                self._socket = None
                self.connected.clear()
                for future in self._calls.values():
                    if not future.done():
                        future.set_result((False, "robot connection lost"))
                self._calls.clear()
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.reconnect_max_s)

    async def _handshake(self, socket: UpstreamSocket) -> None:
        """Authenticate if the robot runs rosauth, then restore subscriptions and advertisements."""
        if self.secret:
            now = int(time.time())
            rand, end, dest = secrets.token_hex(8), now + 86_400, f"robot:{self.robot_id}"
            mac = compute_mac(self.secret, "crowdgrasp-bridge", dest, rand, now, "control", end)
            await socket.send(json.dumps({"op": "auth", "mac": mac, "client": "crowdgrasp-bridge", "dest": dest,
                                          "rand": rand, "t": now, "level": "control", "end": end}))
        for topic, (type_name, _) in self._subscriptions.items():
            await socket.send(json.dumps(_without_none({"op": "subscribe", "id": f"bridge:{topic}", "topic": topic, "type": type_name})))
        for topic, (type_name, _) in self._advertised.items():
            await socket.send(json.dumps({"op": "advertise", "id": f"bridge:{topic}", "topic": topic, "type": type_name}))
        for name, (type_name, _) in self._services.items():
            await socket.send(json.dumps({"op": "advertise_service", "service": name, "type": type_name}))

    def _send(self, message: dict[str, Any]) -> bool:
        socket = self._socket
        if socket is None:
            return False
        asyncio.get_running_loop().create_task(self._send_now(socket, json.dumps(message)))
        return True

    @staticmethod
    async def _send_now(socket: UpstreamSocket, text: str) -> None:
        try:
            await socket.send(text)
        except ConnectionClosed:
            pass

    def _receive(self, frame: str) -> None:
        try:
            message = json.loads(frame)
        except ValueError:
            log.warning("upstream sent malformed JSON")
            return
        op = message.get("op")
        if op == "publish":
            entry = self._subscriptions.get(message.get("topic", ""))
            for listener in list(entry[1]) if entry else []:
                listener(frame, message)
        elif op == "service_response":
            future = self._calls.pop(str(message.get("id")), None)
            if future is not None and not future.done():
                future.set_result((bool(message.get("result", True)), message.get("values")))
        elif op == "call_service":
            service = self._services.get(normalise_name(str(message.get("service", ""))))
            if service is not None:
                asyncio.get_running_loop().create_task(service[1](message))
            else:
                self._send({"op": "service_response", "id": message.get("id"), "service": message.get("service"),
                            "result": False, "values": "service not provided"})
        elif op == "status":
            log.info("upstream status: %s", message.get("msg"))

    # -- API ------------------------------------------------------------------------------
    def subscribe(self, topic: str, type_name: str | None, listener: Listener) -> None:
        entry = self._subscriptions.get(topic)
        if entry is None:
            self._subscriptions[topic] = (type_name, {listener})
            self._send(_without_none({"op": "subscribe", "id": f"bridge:{topic}", "topic": topic, "type": type_name}))
        else:
            entry[1].add(listener)

    def unsubscribe(self, topic: str, listener: Listener) -> None:
        entry = self._subscriptions.get(topic)
        if entry is None:
            return
        entry[1].discard(listener)
        if not entry[1]:
            del self._subscriptions[topic]
            self._send({"op": "unsubscribe", "id": f"bridge:{topic}", "topic": topic})

    def advertise(self, topic: str, type_name: str) -> None:
        known = self._advertised.get(topic)
        self._advertised[topic] = (type_name, (known[1] if known else 0) + 1)
        if known is None:
            self._send({"op": "advertise", "id": f"bridge:{topic}", "topic": topic, "type": type_name})

    def unadvertise(self, topic: str) -> None:
        known = self._advertised.get(topic)
        if known is None:
            return
        if known[1] <= 1:
            del self._advertised[topic]
            self._send({"op": "unadvertise", "id": f"bridge:{topic}", "topic": topic})
        else:
            self._advertised[topic] = (known[0], known[1] - 1)

    def publish(self, topic: str, msg: dict[str, Any]) -> bool:
        return self._send({"op": "publish", "topic": topic, "msg": msg})

    async def call_service(self, service: str, args: Any, timeout: float = 10.0) -> tuple[bool, Any]:
        call_id = f"bridge-call:{next(self._ids)}"
        future: asyncio.Future[tuple[bool, Any]] = asyncio.get_running_loop().create_future()
        self._calls[call_id] = future
        if not self._send({"op": "call_service", "id": call_id, "service": service, "args": args}):
            self._calls.pop(call_id, None)
            return False, "robot not connected"
        try:
            return await asyncio.wait_for(future, timeout)
        except TimeoutError:
            self._calls.pop(call_id, None)
            return False, f"{service}: no answer from the robot in {timeout:.0f} s"

    def advertise_service(self, name: str, type_name: str, handler: Callable[[dict[str, Any]], Coroutine[Any, Any, None]]) -> None:
        self._services[name] = (type_name, handler)
        self._send({"op": "advertise_service", "service": name, "type": type_name})

    def unadvertise_service(self, name: str) -> None:
        if self._services.pop(name, None) is not None:
            self._send({"op": "unadvertise_service", "service": name})

    def service_response(self, call_id: Any, service: str, result: bool, values: Any) -> None:
        self._send({"op": "service_response", "id": call_id, "service": service, "result": result, "values": values})


def _without_none(message: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in message.items() if v is not None}


class UpstreamProxy:
    """OpHandler forwarding authenticated clients' ops to the robot's rosbridge through one link."""

    def __init__(self, link: UpstreamLink, local: LocalGraph) -> None:
        self.link = link
        self.local = local
        self._listeners: dict[tuple[int, str], Listener] = {}
        self._pending: dict[str, tuple[ClientConnection, Any, Any]] = {}  # our id -> (provider, upstream id, service)
        self._ids = itertools.count(1)

    async def close(self) -> None:
        await self.link.close()

    def _is_local_topic(self, topic: Any) -> bool:
        return isinstance(topic, str) and topic in self.local.topics

    def _is_local_service(self, name: str) -> bool:
        """The bridge's own services, and those its clients provide (relayed here, not through the robot)."""
        return name in self.local.services and not name.startswith("/rosapi/")

    async def client_joined(self, client: ClientConnection) -> None:
        if not self.link.connected.is_set():
            client.status("warning", "the robot is not connected yet; requests may fail until it is")

    async def client_left(self, client: ClientConnection) -> None:
        await self.local.client_left(client)
        for (number, topic), listener in list(self._listeners.items()):
            if number == client.number:
                self.link.unsubscribe(topic, listener)
                del self._listeners[(number, topic)]
        for topic in list(client.advertised_topics):
            if not self._is_local_topic(topic):
                self.link.unadvertise(topic)
        for name in list(client.advertised_services):
            self.link.unadvertise_service(name)
        for call_id, (provider, upstream_id, service) in list(self._pending.items()):
            if provider is client:
                self.link.service_response(upstream_id, service, False, "service provider left")
                del self._pending[call_id]

    async def handle(self, client: ClientConnection, message: dict[str, Any]) -> None:
        op, id = message["op"], message.get("id")
        if op in ("subscribe", "unsubscribe", "advertise", "unadvertise", "publish") and self._is_local_topic(message.get("topic")):
            await self.local.handle(client, message)
            return
        if op == "subscribe":
            self._subscribe(client, message)
        elif op == "unsubscribe":
            topic = message.get("topic")
            listener = self._listeners.pop((client.number, topic), None) if isinstance(topic, str) else None
            if listener is None or not isinstance(topic, str):
                client.status("warning", f"unsubscribe: not subscribed to {topic}", id)
                return
            self.link.unsubscribe(topic, listener)
            client.subscriptions.pop(topic, None)
        elif op in ("advertise_service", "unadvertise_service"):
            await self._provide_service(client, message)
        elif op in ("advertise", "unadvertise", "publish"):
            if not client.can_control:
                client.status("error", f"{op}: this session may only watch", id)
                return
            getattr(self, "_" + op)(client, message)
        elif op == "call_service":
            await self._call_service(client, message)
        elif op == "service_response":
            if self.local.is_pending_relay(id):
                await self.local.handle(client, message)  # answer to another client of this bridge
            else:
                self._service_response(client, message)
        else:
            client.status("error", f"Unknown operation: {op}", id)

    def _subscribe(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, id = message.get("topic"), message.get("id")
        throttle, queue = message.get("throttle_rate", 0) or 0, message.get("queue_length", 0) or 0
        if not isinstance(topic, str) or not topic or not isinstance(throttle, int) or not isinstance(queue, int):
            client.status("error", "subscribe: 'topic' must be a string, throttle_rate and queue_length integers", id)
            return
        subscription = client.subscriptions.get(topic)
        if subscription is None:
            subscription = client.subscriptions[topic] = Subscription(topic=topic, type=message.get("type"))
        subscription.ids.add(id)
        subscription.configure(throttle, queue, client.default_queue_length)
        if (client.number, topic) not in self._listeners:
            def listener(frame: str, decoded: dict[str, Any], client: ClientConnection = client, topic: str = topic) -> None:
                client.deliver(topic, frame)

            self._listeners[(client.number, topic)] = listener
            self.link.subscribe(topic, message.get("type"), listener)

    def _advertise(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, type_name = message.get("topic"), message.get("type")
        if not isinstance(topic, str) or not isinstance(type_name, str):
            client.status("error", "advertise: 'topic' and 'type' must be strings", message.get("id"))
            return
        if topic not in client.advertised_topics:
            client.advertised_topics[topic] = type_name
            self.link.advertise(topic, type_name)

    def _unadvertise(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic = message.get("topic")
        if isinstance(topic, str) and client.advertised_topics.pop(topic, None) is not None:
            self.link.unadvertise(topic)

    def _publish(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, msg = message.get("topic"), message.get("msg")
        if not isinstance(topic, str) or topic not in client.advertised_topics:
            client.status("error", f"publish: {topic} is not advertised by this client; advertise it first", message.get("id"))
            return
        if not isinstance(msg, dict):
            client.status("error", "publish: 'msg' must be an object", message.get("id"))
            return
        if not self.link.publish(topic, msg):
            client.status("error", "publish: the robot is not connected", message.get("id"))

    async def _provide_service(self, client: ClientConnection, message: dict[str, Any]) -> None:
        """A client's service is served to the bridge's other clients locally and to the robot's graph upstream."""
        name = message.get("service")
        before = dict(client.advertised_services)
        await self.local.handle(client, message)  # checks control, relays calls between this bridge's clients
        if not isinstance(name, str):
            return
        name = normalise_name(name)
        if message["op"] == "advertise_service" and name in client.advertised_services and name not in before:
            self._advertise_service(client, name, client.advertised_services[name])
        elif message["op"] == "unadvertise_service" and name in before and name not in client.advertised_services:
            self.link.unadvertise_service(name)

    def _advertise_service(self, client: ClientConnection, name: str, type_name: str) -> None:

        async def forward(call: dict[str, Any], client: ClientConnection = client, name: str = name) -> None:
            call_id = f"proxy:{next(self._ids)}"
            self._pending[call_id] = (client, call.get("id"), name)
            client.send({"op": "call_service", "id": call_id, "service": name, "args": call.get("args", {})})

        self.link.advertise_service(name, type_name, forward)

    def _service_response(self, client: ClientConnection, message: dict[str, Any]) -> None:
        pending = self._pending.get(str(message.get("id")))
        if pending is None or pending[0] is not client:
            client.status("error", f"service_response: no pending call with id {message.get('id')}", message.get("id"))
            return
        del self._pending[str(message.get("id"))]
        self.link.service_response(pending[1], pending[2], bool(message.get("result", True)), message.get("values", {}))

    async def _call_service(self, client: ClientConnection, message: dict[str, Any]) -> None:
        routed = await self.local.route_service_call(client, message, self._is_local_service)
        if routed is None:
            return
        name, resolved = routed
        result, values = await self.link.call_service(resolved, message.get("args") or {}, float(message.get("timeout") or 10.0))
        if result and isinstance(values, dict) and resolved in ("/rosapi/topics", "/rosapi/services"):
            values = self._with_local(resolved, values)
        client.send(_response(name, message.get("id"), result, values))

    def _with_local(self, service: str, values: dict[str, Any]) -> dict[str, Any]:
        """rosapi answers from the robot, plus the bridge's own topics and services."""
        if service == "/rosapi/services":
            extra = [n for n in self.local.services if self._is_local_service(n)]
            return {**values, "services": sorted(set(values.get("services", [])) | set(extra))}
        topics, types = list(values.get("topics", [])), list(values.get("types", []))
        for name, entry in self.local.topics.items():
            if name not in topics and entry.exists:
                topics.append(name)
                types.append(entry.type)
        return {**values, "topics": topics, "types": types}


def _response(service: str, id: Any, result: bool, values: Any) -> dict[str, Any]:
    response: dict[str, Any] = {"op": "service_response", "service": service, "values": values, "result": result}
    if id is not None:
        response["id"] = id
    return response


class RosGraspSource:
    """Grasp observations from a real robot's topics, through the upstream link (PR2 names by default)."""

    arms: tuple[str, ...] = ("l", "r")
    base_frame = "base_link"
    pad_raw_per_newton = 1600.0  # fingertip_pressure's force_per_unit for the front cells

    def __init__(self, link: UpstreamLink, topics: TopicNames) -> None:
        self.link = link
        self.topics = topics
        self.tf = TfBuffer()
        self.gaps: dict[str, float] = {}
        self.targets: dict[str, float] = {}
        self.forces: dict[str, tuple[float, float]] = {}
        self.stamp = 0.0
        self._cloud: asyncio.Future[dict[str, Any]] | None = None

    async def start(self) -> None:
        t = self.topics
        self.link.subscribe(t.joint_states, "sensor_msgs/JointState", lambda _f, m: self._joint_states(m["msg"]))
        self.link.subscribe(t.tf, "tf2_msgs/TFMessage", lambda _f, m: self.tf.add_message(m["msg"]))
        self.link.subscribe("/tf_static", "tf2_msgs/TFMessage", lambda _f, m: self.tf.add_message(m["msg"]))
        for side in self.arms:
            self._subscribe_arm(side)

    def _subscribe_arm(self, side: str) -> None:
        t = self.topics
        self.link.subscribe(t.side(t.gripper_state, side), "pr2_controllers_msgs/JointControllerState",
                            lambda _f, m: self._gripper_state(side, m["msg"]))
        self.link.subscribe(t.side(t.pressure, side), "pr2_msgs/PressureState", lambda _f, m: self._pressure(side, m["msg"]))

    def _joint_states(self, msg: dict[str, Any]) -> None:
        for name, position in zip(msg.get("name", []), msg.get("position", [])):
            if name in ("l_gripper_joint", "r_gripper_joint"):
                self.gaps[name[0]] = float(position)
        self.stamp = stamp_seconds(msg.get("header", {}).get("stamp")) or time.time()

    def _gripper_state(self, side: str, msg: dict[str, Any]) -> None:
        if isinstance(msg.get("set_point"), (int, float)):
            self.targets[side] = float(msg["set_point"])

    def _pressure(self, side: str, msg: dict[str, Any]) -> None:
        def newtons(values: list[int]) -> float:
            return float(sum(values[7:22])) / self.pad_raw_per_newton if values else 0.0

        self.forces[side] = (newtons(msg.get("l_finger_tip", [])), newtons(msg.get("r_finger_tip", [])))

    def observe(self) -> dict[str, ArmObservation] | None:
        out = {}
        for side in self.arms:
            tool = self.tf.lookup(self.base_frame, f"{side}_gripper_tool_frame")
            if tool is None or side not in self.gaps:
                continue
            out[side] = ArmObservation(time.time(), self.gaps[side], self.targets.get(side), self.forces.get(side),
                                       tool[0], tool[1])
        return out or None

    async def capture(self, timeout: float = 5.0) -> Capture | None:
        """One PointCloud2 from the depth camera, subscribed only for the capture."""
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()

        def listener(_frame: str, message: dict[str, Any]) -> None:
            if not future.done():
                future.set_result(message["msg"])

        topic = self.topics.head_points
        self.link.subscribe(topic, "sensor_msgs/PointCloud2", listener)
        try:
            msg = await asyncio.wait_for(future, timeout)
        except TimeoutError:
            log.warning("no point cloud on %s within %.0f s", topic, timeout)
            return None
        finally:
            self.link.unsubscribe(topic, listener)
        frame = msg.get("header", {}).get("frame_id", "").lstrip("/")
        camera = self.tf.lookup(self.base_frame, frame)
        if camera is None:
            log.warning("no transform from %s to %s", frame, self.base_frame)
            return None
        points, colours = await asyncio.to_thread(read_point_cloud2, msg)
        points = transform_points(points, camera[0], camera[1])
        links = {}
        for side in self.arms:
            palm = self.tf.lookup(self.base_frame, f"{side}_gripper_palm_link")
            if palm is not None:
                links[f"{side}_gripper_palm_link"] = palm
        stamp = stamp_seconds(msg.get("header", {}).get("stamp")) or time.time()
        return Capture(points, colours, frame, np.asarray(camera[0]), np.asarray(camera[1]), links, stamp)

    def set_highlight(self, section: int | None) -> None:
        """A real table has no projector: the UI shows the section from the bridge's own topic."""
        return None
