"""kind=ros2: rosbridge v2 ops of authenticated clients mapped onto one rclpy node.

Topics and services registered in the ``LocalGraph`` (the recorder's services, grasp events, what a
robot adapter registers) are served locally exactly as in the other modes. Every other topic and
service goes onto DDS: one rclpy subscription per topic however many clients listen (fanned out to
each client's bounded, drop-oldest queues), one publisher per advertised topic, one client per called
service, and an rclpy service for each service a client advertises.

What cannot go onto DDS because its type's package is not installed is still relayed between this
bridge's clients (a warning names the package), as rosbridge_server relays client topics.

Threads: rclpy callbacks run on the runtime's executor threads and only convert the message and hand
the serialised frame to the event loop; coroutines here run rclpy's blocking calls with
``runtime.run``. Neither thread ever waits for the other, nor for a browser.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from robot_bridge.connection import ClientConnection, Subscription
from robot_bridge.graph import MAX_TOPICS_PER_CLIENT, LocalGraph, normalise_name
from robot_bridge.ros2.convert import ConversionError, from_json, to_json
from robot_bridge.ros2.qos import describe, publisher_qos, subscription_qos
from robot_bridge.ros2.rosapi import Ros2Rosapi
from robot_bridge.ros2.runtime import Ros2Runtime
from robot_bridge.ros2.types import UnknownType, message_class, ros2_name, service_class

log = logging.getLogger(__name__)

DEFAULT_CALL_TIMEOUT_S = 10.0
SERVICE_DISCOVERY_S = 3.0  # how long a call waits for a just-started server to be discovered
PROVIDER_TIMEOUT_S = 30.0  # a browser answering a ROS 2 node's call
FRAME_BACKLOG = 64  # frames of one topic waiting for the event loop; beyond it the oldest go
QOS_RECHECK_S = 1.0  # how often subscriptions are matched again to the publishers on the graph


@dataclass
class _DdsTopic:
    """One topic on DDS as this bridge uses it: a shared subscription and/or a shared publisher."""

    name: str
    type: str  # pkg/msg/Type
    cls: Any
    subscription: Any = None
    qos: Any = None  # the subscription's QoSProfile
    subscribers: set[ClientConnection] = field(default_factory=set)
    latched_frames: collections.deque[str] | None = None  # transient-local topics: for late subscribers
    min_interval_s: float = 0.0  # no subscriber wants frames faster: skip conversion of the rest
    last_forwarded: float = 0.0
    publisher: Any = None
    publishers: set[ClientConnection] = field(default_factory=set)
    frames: collections.deque[str] = field(default_factory=lambda: collections.deque(maxlen=FRAME_BACKLOG))
    flush_scheduled: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def unused(self) -> bool:
        return self.subscription is None and self.publisher is None


@dataclass
class _DdsService:
    """A service a client of this bridge provides to the ROS 2 graph."""

    name: str
    type: str
    server: Any
    provider: ClientConnection


class Ros2Graph:
    """OpHandler serving authenticated clients from the local graph and the ROS 2 graph."""

    def __init__(self, runtime: Ros2Runtime, local: LocalGraph) -> None:
        self.runtime = runtime
        self.local = local
        self.rosapi = Ros2Rosapi(runtime, local)
        self._topics: dict[str, _DdsTopic] = {}
        self._clients: dict[str, tuple[str, Any]] = {}  # service -> (type, rclpy client)
        self._services: dict[str, _DdsService] = {}
        self._entities = asyncio.Lock()  # creation and destruction of rclpy entities, in order
        self._callback_group: Any = None
        self._qos_watch: asyncio.Task[None] | None = None
        self._calls: set[asyncio.Task[None]] = set()  # service calls to the graph under way

    async def close(self) -> None:
        """Destroy every entity; the runtime itself is stopped by its owner."""
        if self._qos_watch is not None:
            self._qos_watch.cancel()
            try:
                await self._qos_watch
            except asyncio.CancelledError:
                pass
            self._qos_watch = None
        for task in list(self._calls):
            task.cancel()
        await asyncio.gather(*self._calls, return_exceptions=True)
        if not self.runtime.started:
            return
        node = self.runtime.node
        subscriptions = [t.subscription for t in self._topics.values() if t.subscription is not None]
        publishers = [t.publisher for t in self._topics.values() if t.publisher is not None]
        clients = [c for _, c in self._clients.values()]
        servers = [s.server for s in self._services.values()]
        self._topics.clear()
        self._clients.clear()
        self._services.clear()

        def destroy() -> None:
            for subscription in subscriptions:
                node.destroy_subscription(subscription)
            for publisher in publishers:
                node.destroy_publisher(publisher)
            for client in clients:
                node.destroy_client(client)
            for server in servers:
                node.destroy_service(server)

        await self.runtime.run(destroy)

    # -- OpHandler ------------------------------------------------------------------------
    async def client_joined(self, client: ClientConnection) -> None:
        return None

    async def client_left(self, client: ClientConnection) -> None:
        for topic in [t for t in self._topics.values() if client in t.subscribers]:
            client.subscriptions.pop(topic.name, None)
            await self._drop_subscriber(topic, client)
        for topic in [t for t in self._topics.values() if client in t.publishers]:
            client.advertised_topics.pop(topic.name, None)
            await self._drop_publisher(topic, client)
        for service in [s for s in self._services.values() if s.provider is client]:
            await self._destroy_service(service.name)
        await self.local.client_left(client)

    async def handle(self, client: ClientConnection, message: dict[str, Any]) -> None:
        op = message["op"]
        if op in ("subscribe", "unsubscribe", "advertise", "unadvertise", "publish"):
            topic = message.get("topic")
            if not isinstance(topic, str) or not topic:
                client.status("error", f"{op}: 'topic' must be a non-empty string", message.get("id"))
                return
            # names stay as the client wrote them: its publish frames must carry the same name back
            if topic in self.local.topics and topic not in self._topics:
                await self.local.handle(client, message)
                return
            await getattr(self, "_" + op)(client, message)
        elif op == "call_service":
            await self._call_service(client, message)
        elif op in ("advertise_service", "unadvertise_service"):
            await self._provide_service(client, message)
        elif op == "service_response":
            await self.local.handle(client, message)  # the local graph tracks every relayed call
        else:
            await self.local.handle(client, message)  # unknown ops get the local graph's error

    # -- topics ---------------------------------------------------------------------------
    async def _resolve_topic_type(self, client: ClientConnection, op: str, topic: str, wanted: Any, id: Any) -> Any:
        """(type name, class) for ``topic``, from the op's type or the graph; None after telling the client why."""
        known = self._topics.get(topic)
        if isinstance(wanted, str) and wanted:
            try:
                type_name, cls = ros2_name(wanted), message_class(wanted)
            except UnknownType as exc:
                client.status("error", f"{op}: {topic}: {exc}", id)
                return None
            if known is not None and known.type != type_name:
                client.status("error", f"{op}: {topic} is of type {known.type}, not {wanted}", id)
                return None
            if known is None and not await self._fits_graph(client, op, topic, type_name, id):
                return None
            return type_name, cls
        if known is not None:
            return known.type, known.cls
        types = await self._graph_types(topic)
        if not types:
            client.status("error", f"{op}: topic {topic} does not exist and no type was given", id)
            return None
        try:
            return types[0], message_class(types[0])
        except UnknownType as exc:
            client.status("error", f"{op}: {topic}: {exc}", id)
            return None

    async def _graph_types(self, topic: str) -> list[str]:
        """The types the graph's publishers and subscribers give ``topic`` (empty when nobody uses it)."""
        pairs = await self.runtime.run(self.runtime.node.get_topic_names_and_types)
        resolved = normalise_name(topic)  # rclpy resolves a relative name against the root namespace
        return next((list(types) for name, types in pairs if name == resolved), [])

    async def _fits_graph(self, client: ClientConnection, op: str, topic: str, type_name: str, id: Any) -> bool:
        """False, after telling the client, when the graph already uses ``topic`` with another type (DDS
        would never match the two, and the client would wait for messages that never come)."""
        types = await self._graph_types(topic)
        if types and type_name not in types:
            client.status("error", f"{op}: {topic} is of type {', '.join(types)} on the ROS 2 graph, not {type_name}", id)
            return False
        return True

    async def _subscribe(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, id = message["topic"], message.get("id")
        throttle, queue = message.get("throttle_rate", 0) or 0, message.get("queue_length", 0) or 0
        if isinstance(throttle, bool) or not isinstance(throttle, int) or not isinstance(queue, int) or isinstance(queue, bool):
            client.status("error", "subscribe: throttle_rate and queue_length must be integers", id)
            return
        if topic not in client.subscriptions and len(client.subscriptions) >= MAX_TOPICS_PER_CLIENT:
            client.status("error", f"subscribe: at most {MAX_TOPICS_PER_CLIENT} subscriptions per client", id)
            return
        if message.get("compression") not in (None, "none"):
            client.status("warning", f"subscribe: compression '{message['compression']}' is not supported, sending JSON", id)
        resolved = await self._resolve_topic_type(client, "subscribe", topic, message.get("type"), id)
        if resolved is None:
            return
        async with self._entities:
            entry = self._topics.get(topic) or _DdsTopic(topic, resolved[0], resolved[1])
            self._topics[topic] = entry
            subscription = client.subscriptions.get(topic)
            if subscription is None:
                subscription = client.subscriptions[topic] = Subscription(topic=topic, type=entry.type)
            subscription.ids.add(id)
            subscription.configure(throttle, queue, client.default_queue_length)
            entry.subscribers.add(client)
            self._update_interval(entry)
            if self._qos_watch is None:
                self._qos_watch = asyncio.get_running_loop().create_task(self._watch_qos(), name="ros2-qos-watch")
            if entry.subscription is None:
                try:
                    await self._create_subscription(entry)
                except Exception as exc:  # noqa: BLE001 - rclpy raises several kinds; the client is told
                    log.exception("subscribing to %s failed", topic)
                    entry.subscribers.discard(client)
                    client.subscriptions.pop(topic, None)
                    self._forget_if_unused(entry)
                    client.status("error", f"subscribe: {topic}: {exc}", id)
                    return
            elif entry.latched_frames:
                for frame in list(entry.latched_frames):
                    client.deliver(topic, frame)

    async def _create_subscription(self, entry: _DdsTopic, known_publishers: list[Any] | None = None) -> None:
        node = self.runtime.node
        publishers: list[Any] = known_publishers if known_publishers is not None else \
            await self.runtime.run(functools.partial(node.get_publishers_info_by_topic, entry.name))
        qos = subscription_qos(publishers)
        from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
        from rclpy.qos import DurabilityPolicy

        if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL:
            entry.latched_frames = collections.deque(maxlen=qos.depth)

        from rclpy.event_handler import SubscriptionEventCallbacks

        def on_message(msg: Any) -> None:
            self._on_message(entry, msg)

        def on_incompatible(info: Any) -> None:
            # replaces rclpy's default warning: the QoS watch matches the subscription again
            log.info("a publisher of %s offers QoS incompatible with %s; matching again within %.0f s",
                     entry.name, describe(qos), QOS_RECHECK_S)

        # its own callback group: one topic's callbacks in order, different topics side by side
        events = SubscriptionEventCallbacks(incompatible_qos=on_incompatible)
        entry.subscription = await self.runtime.run(lambda: node.create_subscription(
            entry.cls, entry.name, on_message, qos, callback_group=MutuallyExclusiveCallbackGroup(), event_callbacks=events))
        entry.qos = qos
        log.info("subscribed to %s (%s) on DDS with %s, %d publisher(s)", entry.name, entry.type, describe(qos), len(publishers))

    async def _watch_qos(self) -> None:
        """Match each subscription again to the publishers it should hear: a browser may subscribe before
        the robot is up (or while it restarts), and a best-effort or latched publisher appearing later
        would not match (or not replay) a subscription made without it."""
        node = self.runtime.node
        while True:
            await asyncio.sleep(QOS_RECHECK_S)
            for entry in [e for e in self._topics.values() if e.subscription is not None]:
                try:
                    publishers = await self.runtime.run(functools.partial(node.get_publishers_info_by_topic, entry.name))
                    wanted = subscription_qos(publishers)
                    current = entry.qos
                    if not publishers or current is None or (wanted.reliability, wanted.durability) == (
                            current.reliability, current.durability):
                        continue
                    async with self._entities:
                        if entry.subscription is None or self._topics.get(entry.name) is not entry:
                            continue
                        old, entry.subscription = entry.subscription, None
                        await self.runtime.run(functools.partial(node.destroy_subscription, old))
                        log.info("publishers of %s now offer %s: subscribing again", entry.name, describe(wanted))
                        await self._create_subscription(entry, publishers)
                except Exception:  # noqa: BLE001 - one topic's trouble must not end the watch of the others
                    log.exception("matching the QoS of %s again failed", entry.name)

    def _on_message(self, entry: _DdsTopic, msg: Any) -> None:
        """On an executor thread: serialise once for every subscriber and hand the frame to the loop."""
        now = time.monotonic()
        if entry.min_interval_s > 0 and now - entry.last_forwarded < entry.min_interval_s and entry.latched_frames is None:
            return  # every subscriber throttles: not worth converting
        entry.last_forwarded = now
        try:
            frame = json.dumps({"op": "publish", "topic": entry.name, "msg": to_json(msg)}, separators=(",", ":"), allow_nan=False)
        except (TypeError, ValueError):
            log.exception("cannot convert a %s message on %s to JSON", entry.type, entry.name)
            return
        with entry.lock:
            entry.frames.append(frame)  # bounded: if the loop lags, the oldest frames go
            if entry.flush_scheduled:
                return
            entry.flush_scheduled = True
        self.runtime.call_in_loop(self._flush, entry)

    def _flush(self, entry: _DdsTopic) -> None:
        """On the loop: every waiting frame into each subscriber's own bounded queue."""
        with entry.lock:
            frames = list(entry.frames)
            entry.frames.clear()
            entry.flush_scheduled = False
        if entry.latched_frames is not None:
            entry.latched_frames.extend(frames)
        for frame in frames:
            for client in list(entry.subscribers):
                client.deliver(entry.name, frame)

    def _update_interval(self, entry: _DdsTopic) -> None:
        intervals = [c.subscriptions[entry.name].throttle_s for c in entry.subscribers if entry.name in c.subscriptions]
        entry.min_interval_s = min(intervals) if intervals else 0.0

    async def _unsubscribe(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, id = message["topic"], message.get("id")
        entry = self._topics.get(topic)
        subscription = client.subscriptions.get(topic)
        if entry is None or subscription is None or client not in entry.subscribers:
            client.status("warning", f"unsubscribe: not subscribed to {topic}", id)
            return
        subscription.ids.discard(id)
        if id is None or not subscription.ids:
            client.subscriptions.pop(topic, None)
            await self._drop_subscriber(entry, client)

    async def _drop_subscriber(self, entry: _DdsTopic, client: ClientConnection) -> None:
        async with self._entities:
            entry.subscribers.discard(client)
            self._update_interval(entry)
            if entry.subscribers or entry.subscription is None:
                return
            subscription, entry.subscription, entry.latched_frames = entry.subscription, None, None
            node = self.runtime.node
            await self.runtime.run(lambda: node.destroy_subscription(subscription))
            log.info("unsubscribed from %s on DDS", entry.name)
            self._forget_if_unused(entry)

    def _forget_if_unused(self, entry: _DdsTopic) -> None:
        if entry.unused and self._topics.get(entry.name) is entry:
            del self._topics[entry.name]

    async def _advertise(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, type_name, id = message["topic"], message.get("type"), message.get("id")
        if not self._require_control(client, message):
            return
        if not isinstance(type_name, str) or not type_name:
            client.status("error", "advertise: 'topic' and 'type' must be non-empty strings", id)
            return
        try:
            cls = message_class(type_name)
        except UnknownType as exc:
            # not on DDS, but still relayed between this bridge's clients, as rosbridge_server does
            client.status("warning", f"advertise: {topic} is relayed between this bridge's clients only: {exc}", id)
            await self.local.handle(client, message)
            return
        resolved = ros2_name(type_name)
        entry = self._topics.get(topic)
        if entry is not None and entry.type != resolved:
            client.status("error", f"advertise: {topic} is of type {entry.type}, not {type_name}", id)
            return
        if topic not in client.advertised_topics and len(client.advertised_topics) >= MAX_TOPICS_PER_CLIENT:
            client.status("error", f"advertise: at most {MAX_TOPICS_PER_CLIENT} topics per client", id)
            return
        if entry is None and not await self._fits_graph(client, "advertise", topic, resolved, id):
            return
        async with self._entities:
            entry = self._topics.get(topic) or _DdsTopic(topic, resolved, cls)
            self._topics[topic] = entry
            if entry.publisher is None:
                qos = publisher_qos(bool(message.get("latch")), _queue_size(message.get("queue_size")))
                node = self.runtime.node
                try:
                    entry.publisher = await self.runtime.run(lambda: node.create_publisher(cls, topic, qos))
                except Exception as exc:  # noqa: BLE001 - e.g. an invalid topic name; the client is told
                    self._forget_if_unused(entry)
                    client.status("error", f"advertise: {topic}: {exc}", id)
                    return
                log.info("advertised %s (%s) on DDS with %s", topic, resolved, describe(qos))
            entry.publishers.add(client)
            client.advertised_topics[topic] = resolved

    async def _unadvertise(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic = message["topic"]
        entry = self._topics.get(topic)
        if entry is None or client not in entry.publishers:
            client.status("warning", f"unadvertise: {topic} was not advertised by this client", message.get("id"))
            return
        client.advertised_topics.pop(topic, None)
        await self._drop_publisher(entry, client)

    async def _drop_publisher(self, entry: _DdsTopic, client: ClientConnection) -> None:
        async with self._entities:
            entry.publishers.discard(client)
            if entry.publishers or entry.publisher is None:
                return
            publisher, entry.publisher = entry.publisher, None
            node = self.runtime.node
            await self.runtime.run(lambda: node.destroy_publisher(publisher))
            self._forget_if_unused(entry)

    async def _publish(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, msg, id = message["topic"], message.get("msg"), message.get("id")
        if not self._require_control(client, message):
            return
        entry = self._topics.get(topic)
        if entry is None or client not in entry.publishers or entry.publisher is None:
            client.status("error", f"publish: {topic} is not advertised by this client; advertise it first", id)
            return
        try:
            ros_message = from_json(entry.cls, msg if msg is not None else {})
        except ConversionError as exc:
            client.status("error", f"publish: {topic} ({entry.type}): {exc}", id)
            return
        publisher = entry.publisher
        await self.runtime.run(lambda: publisher.publish(ros_message))

    # -- services -------------------------------------------------------------------------
    async def _call_service(self, client: ClientConnection, message: dict[str, Any]) -> None:
        # the bridge's own services, or another client's (relayed), are served by the local graph; rosapi
        # (read-only, so any session's) from the live ROS 2 graph
        routed = await self.local.route_service_call(
            client, message, lambda resolved: resolved in self.local.services and not self.rosapi.serves(resolved))
        if routed is None:
            return
        name, resolved = routed
        if self.rosapi.serves(resolved):
            await self._answer_rosapi(client, name, resolved, message)
            return
        timeout = message.get("timeout")
        timeout = float(timeout) if isinstance(timeout, (int, float)) and not isinstance(timeout, bool) and timeout > 0 \
            else DEFAULT_CALL_TIMEOUT_S
        # the call runs beside the client's later ops: a slow server must not hold up its publishes
        task = asyncio.get_running_loop().create_task(self._answer_dds_call(client, name, resolved, message, timeout),
                                                      name=f"call {resolved}")
        self._calls.add(task)
        task.add_done_callback(self._calls.discard)

    async def _answer_dds_call(self, client: ClientConnection, name: str, resolved: str, message: dict[str, Any],
                               timeout: float) -> None:
        id = message.get("id")
        try:
            result, values = await self._call_dds(client, resolved, message.get("type"), message.get("args"), timeout, id)
        except Exception as exc:  # noqa: BLE001 - e.g. an invalid service name: the caller gets its answer
            log.warning("call_service %s failed: %s", resolved, exc)
            result, values = False, f"{name}: {exc}"
        client.send(_response(name, id, result, values))

    async def _answer_rosapi(self, client: ClientConnection, name: str, resolved: str, message: dict[str, Any]) -> None:
        args = message.get("args") or {}
        if isinstance(args, list):
            field_name = self.rosapi.request_field(resolved)
            args = {field_name: args[0]} if field_name and args else {}
        if not isinstance(args, dict):
            client.send(_response(name, message.get("id"), False, f"{name}: args must be an object or a list"))
            return
        client.send(_response(name, message.get("id"), True, await self.rosapi.answer(resolved, args)))

    async def _call_dds(self, caller: ClientConnection, name: str, wanted_type: Any, args: Any, timeout: float,
                        id: Any) -> tuple[bool, Any]:
        """Call a service on the ROS 2 graph: (result, values) as a service_response carries them."""
        node = self.runtime.node
        type_name = wanted_type if isinstance(wanted_type, str) and wanted_type else None
        deadline = time.monotonic() + min(timeout, SERVICE_DISCOVERY_S)
        while type_name is None:
            pairs = await self.runtime.run(node.get_service_names_and_types)
            type_name = next((types[0] for service, types in pairs if service == name and types), None)
            if type_name is None:
                if time.monotonic() >= deadline:
                    return False, f"service {name} does not exist"
                await asyncio.sleep(0.1)
        try:
            cls: Any = service_class(type_name)
        except UnknownType as exc:
            caller.status("error", f"call_service: {name}: {exc}", id)
            return False, f"{name}: {exc}"
        try:
            request = _request_from_args(cls.Request, args)
        except ConversionError as exc:
            caller.status("error", f"call_service: {name} ({type_name}): {exc}", id)
            return False, f"{name} ({type_name}) request: {exc}"
        rclpy_client = await self._client_for(name, ros2_name(type_name, "srv"), cls)
        while not rclpy_client.service_is_ready():
            if time.monotonic() >= deadline:
                return False, f"service {name} is not available"
            await asyncio.sleep(0.05)
        loop = asyncio.get_running_loop()
        answer: asyncio.Future[Any] = loop.create_future()

        def done(future: Any) -> None:
            def settle() -> None:
                if answer.done():
                    return
                if future.exception() is not None:
                    answer.set_exception(future.exception())
                else:
                    answer.set_result(future.result())
            self.runtime.call_in_loop(settle)

        pending = await self.runtime.run(lambda: rclpy_client.call_async(request))
        pending.add_done_callback(done)
        try:
            response = await asyncio.wait_for(answer, timeout)
        except TimeoutError:
            rclpy_client.remove_pending_request(pending)
            return False, f"{name}: no answer in {timeout:.0f} s"
        except Exception as exc:  # noqa: BLE001 - the call's own failure, told to the caller
            return False, f"{name}: {exc}"
        return True, to_json(response)

    async def _client_for(self, name: str, type_name: str, cls: Any) -> Any:
        async with self._entities:
            known = self._clients.get(name)
            if known is not None and known[0] == type_name:
                return known[1]
            node = self.runtime.node
            if known is not None:
                old = known[1]
                await self.runtime.run(lambda: node.destroy_client(old))
            rclpy_client: Any = await self.runtime.run(lambda: node.create_client(cls, name))
            self._clients[name] = (type_name, rclpy_client)
            return rclpy_client

    async def _provide_service(self, client: ClientConnection, message: dict[str, Any]) -> None:
        """A client's service: relayed to this bridge's other clients, and served on DDS when its type imports."""
        name = message.get("service")
        before = dict(client.advertised_services)
        await self.local.handle(client, message)  # checks control and ownership; keeps the relay
        if not isinstance(name, str):
            return
        name = normalise_name(name)
        if message["op"] == "unadvertise_service":
            if name in before and name not in client.advertised_services:
                await self._destroy_service(name)
            return
        if name not in client.advertised_services or name in before:
            return
        type_name = client.advertised_services[name]
        try:
            cls = service_class(type_name)
        except UnknownType as exc:
            client.status("warning", f"advertise_service: {name} is served to this bridge's clients only: {exc}", message.get("id"))
            return
        await self._create_service(client, name, ros2_name(type_name, "srv"), cls)

    async def _create_service(self, provider: ClientConnection, name: str, type_name: str, cls: Any) -> None:
        from rclpy.callback_groups import ReentrantCallbackGroup
        from rclpy.task import Future

        runtime, local, loop = self.runtime, self.local, asyncio.get_running_loop()

        async def serve(request: Any, response: Any) -> Any:
            """On the executor: ask the providing browser, without holding an executor thread meanwhile."""
            executor = runtime.executor
            answer: Future[tuple[bool, Any]] = Future(executor=executor)
            answer.add_done_callback(lambda _f: None)  # a done callback wakes the executor to resume this task
            relayed = asyncio.run_coroutine_threadsafe(local.call_provided(name, to_json(request), PROVIDER_TIMEOUT_S), loop)
            relayed.add_done_callback(lambda f: answer.set_result(f.result() if f.exception() is None else (False, str(f.exception()))))
            outcome = await answer
            result, values = outcome if outcome is not None else (False, "no answer")
            if not result:
                log.warning("%s: the providing client failed a ROS 2 call: %s", name, values)
                return response
            try:
                return from_json(cls.Response, values if isinstance(values, dict) else {})
            except ConversionError as exc:
                log.warning("%s: the providing client's response does not fit %s: %s", name, type_name, exc)
                return response

        if self._callback_group is None:
            self._callback_group = ReentrantCallbackGroup()
        group = self._callback_group
        async with self._entities:
            node = self.runtime.node
            server = await self.runtime.run(lambda: node.create_service(cls, name, serve, callback_group=group))
            self._services[name] = _DdsService(name, type_name, server, provider)
        log.info("serving %s (%s) on DDS for %r", name, type_name, provider)

    async def _destroy_service(self, name: str) -> None:
        async with self._entities:
            service = self._services.pop(name, None)
            if service is None:
                return
            node = self.runtime.node
            await self.runtime.run(lambda: node.destroy_service(service.server))

    # -- helpers --------------------------------------------------------------------------
    @staticmethod
    def _require_control(client: ClientConnection, message: dict[str, Any]) -> bool:
        if client.can_control:
            return True
        client.status("error", f"{message['op']}: this session may only watch", message.get("id"))
        return False


def _request_from_args(request_class: Any, args: Any) -> Any:
    """A request from rosbridge ``args``: an object, or a list in the request's field order."""
    if args is None:
        args = {}
    if isinstance(args, list):
        fields = list(request_class.get_fields_and_field_types())
        if len(args) > len(fields):
            raise ConversionError("args", f"{len(args)} positional args for a request of {len(fields)} fields")
        args = dict(zip(fields, args))
    if not isinstance(args, dict):
        raise ConversionError("args", "must be an object or a list")
    return from_json(request_class, args)


def _queue_size(value: Any) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else 10


def _response(service: str, id: Any, result: bool, values: Any) -> dict[str, Any]:
    response: dict[str, Any] = {"op": "service_response", "service": service, "values": values, "result": result}
    if id is not None:
        response["id"] = id
    return response
