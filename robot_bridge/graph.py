"""The bridge's own ROS graph: topics and services of the robot, relayed client topics, rosapi.

Like rosbridge_server, topics and services that clients advertise are relayed to other clients,
so any roslibjs or roslibpy program works against the simulated robot.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from robot_bridge.connection import ClientConnection, Subscription

log = logging.getLogger(__name__)

PublishHandler = Callable[[dict[str, Any], ClientConnection], None]
ServiceHandler = Callable[[dict[str, Any], ClientConnection], Awaitable[dict[str, Any]]]
SERVICE_CALL_TIMEOUT_S = 60.0
MAX_TOPICS_PER_CLIENT = 256  # subscriptions, and separately advertisements: bounds a hostile client
READ_ONLY_PREFIXES = ("/rosapi/",)  # the robot's services a watch-only session may call


class ServiceFailure(Exception):
    """A service handler's refusal; the message becomes the response's ``values``."""


def normalise_type(type_name: str) -> str:
    """``pkg/msg/Type`` (ROS 2) and ``pkg/Type`` (ROS 1) name the same type here."""
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] in ("msg", "srv", "action"):
        return f"{parts[0]}/{parts[2]}"
    return type_name


def normalise_name(name: str) -> str:
    """Relative names resolve against the root namespace (roslibjs 2.x sends ``rosapi/topics``)."""
    return name if name.startswith("/") else "/" + name


@dataclass
class TopicEntry:
    name: str
    type: str
    robot_publishes: bool = False  # the robot is a publisher
    on_publish: PublishHandler | None = None  # the robot consumes client publishes
    on_subscribers: Callable[[int], None] | None = None
    latch: bool = False
    latched: str | None = None
    publishers: set[ClientConnection] = field(default_factory=set)
    subscribers: set[ClientConnection] = field(default_factory=set)

    @property
    def exists(self) -> bool:
        return self.robot_publishes or self.on_publish is not None or bool(self.publishers)


@dataclass
class ServiceEntry:
    name: str
    type: str
    handler: ServiceHandler | None = None  # None: provided by ``provider``
    provider: ClientConnection | None = None
    control_only: bool = True
    request_fields: tuple[str, ...] = ()  # maps list-style args onto names


@dataclass
class _PendingCall:
    """A call relayed to the client that provides the service, waiting for its service_response."""

    caller: ClientConnection | None  # None: a caller outside the bridge's clients (a ROS 2 node)
    caller_id: Any
    service: str
    future: asyncio.Future[tuple[bool, Any]]

    def reply(self, result: bool, values: Any) -> None:
        if not self.future.done():
            self.future.set_result((result, values))
        if self.caller is not None:
            self.caller.send(_service_response(self.service, self.caller_id, result, values))


class LocalGraph:
    """Serves authenticated clients' ops from in-process topics and services."""

    def __init__(self) -> None:
        self.topics: dict[str, TopicEntry] = {}
        self.services: dict[str, ServiceEntry] = {}
        self._pending: dict[str, _PendingCall] = {}
        self._call_numbers = itertools.count(1)
        self._register_rosapi()

    # -- robot side -----------------------------------------------------------------------
    def add_topic(
        self,
        name: str,
        type: str,
        *,
        robot_publishes: bool = False,
        on_publish: PublishHandler | None = None,
        on_subscribers: Callable[[int], None] | None = None,
        latch: bool = False,
    ) -> None:
        entry = self.topics.get(name) or TopicEntry(name=name, type=normalise_type(type))
        entry.type = normalise_type(type)
        entry.robot_publishes = entry.robot_publishes or robot_publishes
        entry.on_publish = on_publish or entry.on_publish
        entry.on_subscribers = on_subscribers or entry.on_subscribers
        entry.latch = entry.latch or latch
        self.topics[name] = entry

    def add_service(
        self, name: str, type: str, handler: ServiceHandler, *, control_only: bool = True, request_fields: tuple[str, ...] = ()
    ) -> None:
        self.services[name] = ServiceEntry(
            name=name, type=normalise_type(type), handler=handler, control_only=control_only, request_fields=request_fields
        )

    def subscriber_count(self, topic: str) -> int:
        entry = self.topics.get(topic)
        return len(entry.subscribers) if entry else 0

    def publish(self, topic: str, msg: dict[str, Any]) -> None:
        """Publish from the robot; call on the event loop. Serialised once for all subscribers."""
        entry = self.topics[topic]
        if not entry.subscribers and not entry.latch:
            return
        text = json.dumps({"op": "publish", "topic": topic, "msg": msg}, separators=(",", ":"))
        self._fan_out(entry, text)

    def _fan_out(self, entry: TopicEntry, text: str) -> None:
        if entry.latch:
            entry.latched = text
        for client in entry.subscribers:
            client.deliver(entry.name, text)

    # -- client side ----------------------------------------------------------------------
    async def client_joined(self, client: ClientConnection) -> None:
        return None

    async def client_left(self, client: ClientConnection) -> None:
        for topic in list(client.subscriptions):
            self._unsubscribe(client, topic)
        for entry in list(self.topics.values()):
            if client in entry.publishers:
                entry.publishers.discard(client)
                self._forget_if_unused(entry.name)
        for name in list(client.advertised_services):
            self.services.pop(name, None)
        for call_id, pending in list(self._pending.items()):
            if pending.caller is client:
                self._pending.pop(call_id)
            elif self.services.get(pending.service) is None and not pending.future.done():
                pending.reply(False, "service provider left")
                self._pending.pop(call_id)

    async def handle(self, client: ClientConnection, message: dict[str, Any]) -> None:
        op = message["op"]
        method = getattr(self, "_op_" + op, None)
        if method is None:
            client.status("error", f"Unknown operation: {op}. Allowed operations: {', '.join(OPS)}", message.get("id"))
            return
        await method(client, message)

    def _require_control(self, client: ClientConnection, message: dict[str, Any]) -> bool:
        if client.can_control:
            return True
        client.status("error", f"{message['op']}: this session may only watch", message.get("id"))
        return False

    async def _op_subscribe(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, id = message.get("topic"), message.get("id")
        if not isinstance(topic, str) or not topic:
            client.status("error", "subscribe: 'topic' must be a non-empty string", id)
            return
        throttle, queue = message.get("throttle_rate", 0) or 0, message.get("queue_length", 0) or 0
        if not isinstance(throttle, int) or not isinstance(queue, int) or isinstance(throttle, bool):
            client.status("error", "subscribe: throttle_rate and queue_length must be integers", id)
            return
        wanted = message.get("type")
        entry = self.topics.get(topic)
        if entry is not None and wanted and normalise_type(wanted) != entry.type:
            client.status("error", f"subscribe: {topic} is of type {entry.type}, not {wanted}", id)
            return
        if topic not in client.subscriptions and len(client.subscriptions) >= MAX_TOPICS_PER_CLIENT:
            client.status("error", f"subscribe: at most {MAX_TOPICS_PER_CLIENT} subscriptions per client", id)
            return
        if entry is None:
            if not isinstance(wanted, str) or not wanted:
                client.status("error", f"subscribe: topic {topic} does not exist and no type was given", id)
                return
            entry = self.topics[topic] = TopicEntry(name=topic, type=normalise_type(wanted))
            client.status("warning", f"subscribe: {topic} has no publisher yet", id)
        if message.get("compression") not in (None, "none"):
            client.status("warning", f"subscribe: compression '{message['compression']}' is not supported, sending JSON", id)
        subscription = client.subscriptions.get(topic)
        if subscription is None:
            subscription = client.subscriptions[topic] = Subscription(topic=topic, type=entry.type)
        subscription.ids.add(id)
        subscription.configure(throttle, queue, client.default_queue_length)
        before = len(entry.subscribers)
        entry.subscribers.add(client)
        if entry.latched is not None:
            client.deliver(topic, entry.latched)
        if len(entry.subscribers) != before and entry.on_subscribers is not None:
            entry.on_subscribers(len(entry.subscribers))

    async def _op_unsubscribe(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, id = message.get("topic"), message.get("id")
        subscription = client.subscriptions.get(topic) if isinstance(topic, str) else None
        if subscription is None or not isinstance(topic, str):
            client.status("warning", f"unsubscribe: not subscribed to {topic}", id)
            return
        subscription.ids.discard(id)
        if id is None or not subscription.ids:
            self._unsubscribe(client, topic)

    def _unsubscribe(self, client: ClientConnection, topic: str) -> None:
        client.subscriptions.pop(topic, None)
        entry = self.topics.get(topic)
        if entry is None or client not in entry.subscribers:
            return
        entry.subscribers.discard(client)
        if entry.on_subscribers is not None:
            entry.on_subscribers(len(entry.subscribers))
        self._forget_if_unused(topic)

    def _forget_if_unused(self, topic: str) -> None:
        """Client-created topics go when their last publisher and subscriber do."""
        entry = self.topics.get(topic)
        if entry is not None and not entry.exists and not entry.subscribers and entry.on_subscribers is None:
            del self.topics[topic]

    async def _op_advertise(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, type_name, id = message.get("topic"), message.get("type"), message.get("id")
        if not self._require_control(client, message):
            return
        if not isinstance(topic, str) or not topic or not isinstance(type_name, str) or not type_name:
            client.status("error", "advertise: 'topic' and 'type' must be non-empty strings", id)
            return
        entry = self.topics.get(topic)
        if entry is not None and entry.type != normalise_type(type_name):
            client.status("error", f"advertise: {topic} is of type {entry.type}, not {type_name}", id)
            return
        if entry is not None and entry.robot_publishes and entry.on_publish is None:
            client.status("error", f"advertise: {topic} is published by the robot only", id)
            return
        if topic not in client.advertised_topics and len(client.advertised_topics) >= MAX_TOPICS_PER_CLIENT:
            client.status("error", f"advertise: at most {MAX_TOPICS_PER_CLIENT} topics per client", id)
            return
        if entry is None:
            entry = self.topics[topic] = TopicEntry(name=topic, type=normalise_type(type_name), latch=bool(message.get("latch")))
        entry.publishers.add(client)
        client.advertised_topics[topic] = entry.type

    async def _op_unadvertise(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic = message.get("topic")
        entry = self.topics.get(topic) if isinstance(topic, str) else None
        if entry is None or not isinstance(topic, str) or client not in entry.publishers:
            client.status("warning", f"unadvertise: {topic} was not advertised by this client", message.get("id"))
            return
        entry.publishers.discard(client)
        client.advertised_topics.pop(topic, None)
        self._forget_if_unused(topic)

    async def _op_publish(self, client: ClientConnection, message: dict[str, Any]) -> None:
        topic, msg, id = message.get("topic"), message.get("msg"), message.get("id")
        if not self._require_control(client, message):
            return
        entry = self.topics.get(topic) if isinstance(topic, str) else None
        if entry is None or client not in entry.publishers:
            client.status("error", f"publish: {topic} is not advertised by this client; advertise it first", id)
            return
        if not isinstance(msg, dict):
            client.status("error", f"publish: 'msg' must be an object of type {entry.type}", id)
            return
        if entry.on_publish is not None:
            try:
                entry.on_publish(msg, client)
            except (ValueError, TypeError, KeyError) as exc:
                client.status("error", f"publish: {topic} ({entry.type}): {exc}", id)
                return
        if entry.subscribers or entry.latch:
            self._fan_out(entry, json.dumps({"op": "publish", "topic": topic, "msg": msg}, separators=(",", ":")))

    async def route_service_call(self, client: ClientConnection, message: dict[str, Any],
                                 is_local: Callable[[str], bool]) -> tuple[str, str] | None:
        """For a bridge in front of a robot's graph: ``(name as written, resolved name)`` of a ``call_service``
        op that goes to the robot; None when it was dealt with here: no service named (an error), a service
        ``is_local`` says is served by this graph (handled), or a watch-only session calling a robot
        service other than a read-only one (refused)."""
        name, id = message.get("service"), message.get("id")
        if not isinstance(name, str) or not name:
            client.status("error", "call_service: 'service' must be a non-empty string", id)
            return None
        resolved = normalise_name(name)
        if is_local(resolved):
            await self.handle(client, message)
            return None
        if not client.can_control and not resolved.startswith(READ_ONLY_PREFIXES):
            client.send(_service_response(name, id, False, f"{name}: this session may only watch"))
            return None
        return name, resolved

    async def _op_call_service(self, client: ClientConnection, message: dict[str, Any]) -> None:
        name, id = message.get("service"), message.get("id")
        if not isinstance(name, str) or not name:
            client.status("error", "call_service: 'service' must be a non-empty string", id)
            return
        service = self.services.get(normalise_name(name))
        if service is None:
            client.send(_service_response(name, id, False, f"service {name} does not exist"))
            return
        if service.control_only and not client.can_control:
            client.send(_service_response(name, id, False, f"{name}: this session may only watch"))
            return
        args = message.get("args") or {}
        if isinstance(args, list):
            if len(args) > len(service.request_fields) and service.handler is not None:
                client.send(_service_response(name, id, False, f"{name}: too many positional args"))
                return
            args = dict(zip(service.request_fields, args)) if service.handler is not None else args
        elif not isinstance(args, dict):
            client.send(_service_response(name, id, False, f"{name}: args must be an object or a list"))
            return
        if service.handler is None:
            await self._forward_call(client, message, service, args)
            return
        assert isinstance(args, dict)  # positional args became named ones above for local handlers
        try:
            values = await service.handler(args, client)
        except (ServiceFailure, ValueError, TypeError, KeyError) as exc:
            client.send(_service_response(name, id, False, str(exc)))
            return
        client.send(_service_response(name, id, True, values))

    async def _forward_call(self, client: ClientConnection, message: dict[str, Any], service: ServiceEntry, args: Any) -> None:
        self._relay(client, message.get("id"), service, args, float(message.get("timeout") or SERVICE_CALL_TIMEOUT_S))

    def _relay(self, caller: ClientConnection | None, caller_id: Any, service: ServiceEntry, args: Any,
               timeout: float) -> asyncio.Future[tuple[bool, Any]]:
        """Hand a call to the client providing ``service``; the future gets (result, values)."""
        assert service.provider is not None
        call_id = f"relay:{next(self._call_numbers)}"
        future: asyncio.Future[tuple[bool, Any]] = asyncio.get_running_loop().create_future()
        self._pending[call_id] = _PendingCall(caller, caller_id, service.name, future)
        service.provider.send({"op": "call_service", "id": call_id, "service": service.name, "args": args})
        asyncio.get_running_loop().create_task(self._time_out_call(call_id, timeout))
        return future

    def provides(self, name: str) -> bool:
        """Whether a client of this bridge provides service ``name`` (advertise_service)."""
        service = self.services.get(normalise_name(name))
        return service is not None and service.provider is not None

    def is_pending_relay(self, call_id: Any) -> bool:
        """Whether ``call_id`` names a relayed call awaiting a provider's service_response."""
        return isinstance(call_id, str) and call_id in self._pending

    async def call_provided(self, name: str, args: dict[str, Any], timeout: float = SERVICE_CALL_TIMEOUT_S) -> tuple[bool, Any]:
        """Call a client-provided service on behalf of a caller outside the bridge (e.g. a ROS 2 node)."""
        service = self.services.get(normalise_name(name))
        if service is None or service.provider is None:
            return False, f"service {name} is not provided by any client"
        return await self._relay(None, None, service, args, timeout)

    async def _time_out_call(self, call_id: str, timeout: float) -> None:
        pending = self._pending.get(call_id)
        if pending is None:
            return
        try:
            await asyncio.wait_for(asyncio.shield(pending.future), timeout)
        except TimeoutError:
            if self._pending.pop(call_id, None) is not None:
                pending.reply(False, "service call timed out")

    async def _op_advertise_service(self, client: ClientConnection, message: dict[str, Any]) -> None:
        name, type_name, id = message.get("service"), message.get("type"), message.get("id")
        if not self._require_control(client, message):
            return
        if not isinstance(name, str) or not name or not isinstance(type_name, str):
            client.status("error", "advertise_service: 'service' and 'type' must be strings", id)
            return
        name = normalise_name(name)
        existing = self.services.get(name)
        if existing is not None and existing.provider is not client:
            client.status("error", f"advertise_service: {name} is already provided", id)
            return
        self.services[name] = ServiceEntry(name=name, type=normalise_type(type_name), provider=client)
        client.advertised_services[name] = type_name

    async def _op_unadvertise_service(self, client: ClientConnection, message: dict[str, Any]) -> None:
        name = message.get("service")
        name = normalise_name(name) if isinstance(name, str) else ""
        service = self.services.get(name)
        if service is None or service.provider is not client:
            client.status("warning", f"unadvertise_service: {name} was not advertised by this client", message.get("id"))
            return
        del self.services[name]
        client.advertised_services.pop(name, None)

    async def _op_service_response(self, client: ClientConnection, message: dict[str, Any]) -> None:
        call_id = message.get("id")
        pending = self._pending.get(call_id) if isinstance(call_id, str) else None
        if pending is None or not isinstance(call_id, str) or self.services.get(pending.service, ServiceEntry("", "")).provider is not client:
            client.status("error", f"service_response: no pending call with id {call_id}", call_id)
            return
        del self._pending[call_id]
        pending.reply(bool(message.get("result", True)), message.get("values", {}))

    # -- rosapi -----------------------------------------------------------------------------
    def _register_rosapi(self) -> None:
        async def topics(args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
            live = sorted((e.name, e.type) for e in self.topics.values() if e.exists)
            return {"topics": [n for n, _ in live], "types": [t for _, t in live]}

        async def topic_type(args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
            entry = self.topics.get(str(args.get("topic", "")))
            return {"type": entry.type if entry and entry.exists else ""}

        async def topics_for_type(args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
            wanted = normalise_type(str(args.get("type", "")))
            return {"topics": sorted(e.name for e in self.topics.values() if e.exists and e.type == wanted)}

        async def services(args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
            return {"services": sorted(self.services)}

        async def service_type(args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
            entry = self.services.get(normalise_name(str(args.get("service", "/"))))
            return {"type": entry.type if entry else ""}

        for name, type_name, handler, fields in (
            ("/rosapi/topics", "rosapi/Topics", topics, ()),
            ("/rosapi/topic_type", "rosapi/TopicType", topic_type, ("topic",)),
            ("/rosapi/topics_for_type", "rosapi/TopicsForType", topics_for_type, ("type",)),
            ("/rosapi/services", "rosapi/Services", services, ()),
            ("/rosapi/service_type", "rosapi/ServiceType", service_type, ("service",)),
        ):
            self.add_service(name, type_name, handler, control_only=False, request_fields=fields)


OPS = (
    "auth",
    "subscribe",
    "unsubscribe",
    "advertise",
    "unadvertise",
    "publish",
    "call_service",
    "advertise_service",
    "unadvertise_service",
    "service_response",
    "set_level",
)


def _service_response(service: str, id: Any, result: bool, values: Any) -> dict[str, Any]:
    response: dict[str, Any] = {"op": "service_response", "service": service, "values": values, "result": result}
    if id is not None:
        response["id"] = id
    return response
