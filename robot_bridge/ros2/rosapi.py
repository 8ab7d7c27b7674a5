"""``/rosapi/*`` answered from the live ROS 2 graph plus the bridge's local topics and services.

Types from the graph are given as ROS 2 spells them (``std_msgs/msg/String``), as rosbridge_server's
rosapi on ROS 2 does; the bridge's local entries keep the names they were registered with.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

from robot_bridge.graph import LocalGraph, normalise_name, normalise_type
from robot_bridge.ros2.runtime import Ros2Runtime

ROSAPI_TYPES = {
    "/rosapi/topics": "rosapi/Topics",
    "/rosapi/topic_type": "rosapi/TopicType",
    "/rosapi/topics_for_type": "rosapi/TopicsForType",
    "/rosapi/services": "rosapi/Services",
    "/rosapi/service_type": "rosapi/ServiceType",
    "/rosapi/nodes": "rosapi/Nodes",
    "/rosapi/publishers": "rosapi/Publishers",
    "/rosapi/subscribers": "rosapi/Subscribers",
}


class Ros2Rosapi:
    """The rosapi services of a ``--ros2`` bridge."""

    def __init__(self, runtime: Ros2Runtime, local: LocalGraph) -> None:
        self.runtime = runtime
        self.local = local
        self._answers: dict[str, Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]] = {
            "/rosapi/topics": self._topics,
            "/rosapi/topic_type": self._topic_type,
            "/rosapi/topics_for_type": self._topics_for_type,
            "/rosapi/services": self._services,
            "/rosapi/service_type": self._service_type,
            "/rosapi/nodes": self._nodes,
            "/rosapi/publishers": self._publishers,
            "/rosapi/subscribers": self._subscribers,
        }

    @staticmethod
    def request_field(name: str) -> str | None:
        """The one request field of a rosapi service, for list-style args."""
        return {"/rosapi/topic_type": "topic", "/rosapi/topics_for_type": "type", "/rosapi/service_type": "service",
                "/rosapi/publishers": "topic", "/rosapi/subscribers": "topic"}.get(name)

    def serves(self, name: str) -> bool:
        return normalise_name(name) in self._answers

    async def answer(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
        return await self._answers[normalise_name(name)](args)

    # -- answers --------------------------------------------------------------------------
    async def _graph_topics(self) -> dict[str, str]:
        node = self.runtime.node
        pairs = await self.runtime.run(node.get_topic_names_and_types)
        return {name: types[0] for name, types in pairs if types}

    def _local_topics(self) -> dict[str, str]:
        return {name: entry.type for name, entry in self.local.topics.items() if entry.exists}

    async def _all_topics(self) -> dict[str, str]:
        return {**await self._graph_topics(), **self._local_topics()}

    async def _topics(self, args: dict[str, Any]) -> dict[str, Any]:
        topics = sorted((await self._all_topics()).items())
        return {"topics": [n for n, _ in topics], "types": [t for _, t in topics]}

    async def _topic_type(self, args: dict[str, Any]) -> dict[str, Any]:
        return {"type": (await self._all_topics()).get(normalise_name(str(args.get("topic", ""))), "")}

    async def _topics_for_type(self, args: dict[str, Any]) -> dict[str, Any]:
        wanted = normalise_type(str(args.get("type", "")))
        return {"topics": sorted(n for n, t in (await self._all_topics()).items() if normalise_type(t) == wanted)}

    async def _all_services(self) -> dict[str, str]:
        node = self.runtime.node
        pairs = await self.runtime.run(node.get_service_names_and_types)
        graph = {name: types[0] for name, types in pairs if types}
        local = {name: entry.type for name, entry in self.local.services.items()}
        return {**graph, **local, **ROSAPI_TYPES}

    async def _services(self, args: dict[str, Any]) -> dict[str, Any]:
        return {"services": sorted(await self._all_services())}

    async def _service_type(self, args: dict[str, Any]) -> dict[str, Any]:
        return {"type": (await self._all_services()).get(normalise_name(str(args.get("service", ""))), "")}

    async def _nodes(self, args: dict[str, Any]) -> dict[str, Any]:
        node = self.runtime.node
        pairs = await self.runtime.run(node.get_node_names_and_namespaces)
        return {"nodes": sorted(f"{ns.rstrip('/')}/{name}" for name, ns in pairs)}

    async def _endpoints(self, args: dict[str, Any], publishers: bool) -> list[str]:
        node, topic = self.runtime.node, normalise_name(str(args.get("topic", "")))
        query = node.get_publishers_info_by_topic if publishers else node.get_subscriptions_info_by_topic
        infos = await self.runtime.run(lambda: query(topic))
        return sorted({f"{info.node_namespace.rstrip('/')}/{info.node_name}" for info in infos})

    async def _publishers(self, args: dict[str, Any]) -> dict[str, Any]:
        return {"publishers": await self._endpoints(args, True)}

    async def _subscribers(self, args: dict[str, Any]) -> dict[str, Any]:
        return {"subscribers": await self._endpoints(args, False)}
