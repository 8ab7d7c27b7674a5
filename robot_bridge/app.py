"""Assembles a bridge from its configuration: protocol server, robot kind, recorder, uploader."""

from __future__ import annotations

import asyncio
import json
import logging
import re
from collections.abc import Callable
from typing import Any

from robot_bridge.config import BridgeConfig
from robot_bridge.connection import ClientConnection
from robot_bridge.graph import LocalGraph, ServiceFailure
from robot_bridge.recorder import GraspRecorder, GraspSource
from robot_bridge.server import OpHandler, RosbridgeServer
from robot_bridge.session_watch import GateTimings, SessionGate
from robot_bridge.uploader import GraspUploader

log = logging.getLogger(__name__)


class Bridge:
    """One running bridge. ``await start()`` returns the bound port; ``await stop()`` undoes it."""

    def __init__(self, config: BridgeConfig, http_transport: Any = None) -> None:
        """``http_transport``: an httpx transport for the uploader (e.g. ASGI, to test against the app)."""
        if config.kind not in ("sim", "ros", "ros2"):
            raise ValueError(f"unknown robot kind {config.kind!r}")
        if config.kind == "ros" and not config.upstream_url:
            raise ValueError("kind 'ros' needs upstream_url (the robot's rosbridge_server)")
        self.config = config
        self.graph = LocalGraph()
        self.server: RosbridgeServer | None = None
        self.uploader: GraspUploader | None = None
        self.recorder: GraspRecorder | None = None
        self.world: Any = None
        self.renderer: Any = None
        self.robot: Any = None
        self.proxy: Any = None
        self.ros2_runtime: Any = None  # kind "ros2": robot_bridge.ros2.runtime.Ros2Runtime
        self.ros2_graph: Any = None  # kind "ros2": robot_bridge.ros2.graph.Ros2Graph, the op handler
        self.ros2_robot: Any = None  # kind "ros2": what _attach_ros2_robot attached (stopped with the bridge)
        self.port: int | None = None
        self.http_transport = http_transport
        self.gate: SessionGate | None = None
        self._watch: asyncio.Task[None] | None = None
        self._watch_stop = asyncio.Event()
        self._heartbeat: asyncio.Task[None] | None = None

    async def start(self) -> int:
        config = self.config
        loop = asyncio.get_running_loop()
        handler: OpHandler
        source: GraspSource
        if config.kind == "sim":
            source = await self._start_sim(loop)
            handler = self.graph
        elif config.kind == "ros2":
            source = await self._start_ros2(loop)
            handler = self.ros2_graph
        else:
            from robot_bridge.proxy import RosGraspSource, UpstreamLink, UpstreamProxy

            link = UpstreamLink(config.upstream_url or "", secret=config.upstream_secret,
                                robot_id=config.upstream_robot_id or config.robot_id)
            link.start()
            self.proxy = UpstreamProxy(link, self.graph)
            source = RosGraspSource(link, config.topics)
            await source.start()
            handler = self.proxy
        self.uploader = GraspUploader(config.spool_dir, config.backend_url, config.robot_token, config.upload_retry_initial_s,
                                      config.upload_retry_max_s, config.upload_timeout_s, transport=self.http_transport)
        self.uploader.start()
        from robot_bridge.sim.scene import section_at, table_sections

        self.graph.add_topic(config.topics.grasp_events, "std_msgs/String", robot_publishes=True)
        self.graph.add_topic(config.topics.highlighted_section, "std_msgs/Int32", robot_publishes=True, latch=True)
        self.recorder = GraspRecorder(source, self.uploader, section_at, len(table_sections()), seed=config.seed,
                                      on_event=self._publish_event)
        self._add_recorder_services(self.recorder)
        self.recorder.start()
        self.gate = self._make_gate()
        self.server = RosbridgeServer(handler, config.robot_id, config.secret, config.clock_skew_s, config.default_queue_length,
                                      config.max_message_bytes, config.send_timeout_s, on_control_lost=self._control_lost,
                                      auth_timeout_s=config.auth_timeout_s, publish_topics=config.publish_allow_list(),
                                      gate=self.gate)
        self.port = await self.server.start(config.host, config.port)
        self._watch_stop = asyncio.Event()
        if self.gate is not None:
            self.gate.server = self.server
            self._watch = loop.create_task(self.gate.run(self._watch_stop), name="bridge-grant-watch")
            self._start_heartbeat(loop)
        return self.port

    def _make_gate(self) -> SessionGate | None:
        """The backend's word on each MAC, when the bridge knows its backend (else MACs end at their end)."""
        config = self.config
        if not (config.backend_url and config.robot_token):
            return None
        timings = GateTimings(config.grant_check_timeout_s, config.grant_watch_wait_s,
                              config.grant_watch_retry_initial_s, config.grant_watch_retry_max_s)
        return SessionGate(config.backend_url, config.robot_token, timings, transport=self.http_transport)

    def _start_heartbeat(self, loop: asyncio.AbstractEventLoop) -> None:
        from robot_bridge.heartbeat import StepRate, send_heartbeats

        world = self.world
        sim_rate = StepRate(lambda: world.steps) if world is not None else None

        def report() -> dict[str, Any]:
            return {"sim_rate_hz": sim_rate() if sim_rate is not None else None,
                    "spooled_records": len(self.uploader.pending()) if self.uploader is not None else 0,
                    "connected_clients": len(self.server.clients) if self.server is not None else 0}

        self._heartbeat = loop.create_task(send_heartbeats(
            self.config.backend_url or "", self.config.robot_token or "", self.config.heartbeat_s, self._watch_stop,
            report, self.http_transport), name="bridge-heartbeat")

    async def _start_sim(self, loop: asyncio.AbstractEventLoop) -> GraspSource:
        from robot_bridge.sim.physics import SimWorld
        from robot_bridge.sim.render import Renderer
        from robot_bridge.sim.robot import SimRobot

        config = self.config
        object_dirs = [config.objects_dir / name for name in config.object_names]
        missing = [str(d) for d in object_dirs if not (d / "collision.obj").exists()]
        if missing:
            raise FileNotFoundError(f"object meshes not found: {', '.join(missing)} (set CROWDGRASP_OBJECTS_DIR)")
        # loading meshes and settling the table takes seconds: keep the event loop free meanwhile
        self.world = await asyncio.to_thread(
            SimWorld, object_dirs, config.physics_hz, config.joint_state_hz, config.seed,
            config.spool_dir / "table-state.json", config.realtime)
        self.renderer = await asyncio.to_thread(Renderer, self.world.spec)
        self.robot = SimRobot(config, self.world, self.renderer, self.graph)
        self.robot.start(loop)
        self.world.start()
        return self.robot

    async def _start_ros2(self, loop: asyncio.AbstractEventLoop) -> GraspSource:
        """Join the robot's ROS 2 graph as one rclpy node; generic topics and services go onto DDS."""
        from robot_bridge.ros2.graph import Ros2Graph
        from robot_bridge.ros2.runtime import Ros2Runtime, require_rclpy

        require_rclpy()
        self.ros2_runtime = Ros2Runtime(ros2_node_name(self.config.robot_id), domain_id=self.config.domain_id)
        await asyncio.to_thread(self.ros2_runtime.start, loop)  # DDS participant start-up takes a moment
        self.ros2_graph = Ros2Graph(self.ros2_runtime, self.graph)
        return await self._attach_ros2_robot(self.ros2_runtime)

    async def _attach_ros2_robot(self, runtime: Any) -> GraspSource:
        """The robot adapter hook of kind "ros2": register the robot's browser interface on ``self.graph``
        and return the grasp source the recorder reads. Today the PR2 profile (robot_bridge.ros2.pr2)."""
        from robot_bridge.ros2.pr2 import attach_pr2

        def notify(level: str, message: str) -> None:
            for client in list(self.server.clients if self.server is not None else ()):
                client.status(level, message)

        self.ros2_robot = await attach_pr2(runtime, self.graph, self.config, notify)
        return self.ros2_robot.source

    def _control_lost(self) -> None:
        """Nobody is in control: the arms stop where they are (the grippers keep what they hold)."""
        if self.world is not None:
            for side in ("l", "r"):
                self.world.stop_arm(side)

    def _publish_event(self, event: dict[str, Any]) -> None:
        log.info("grasp event: %s", event)
        self.graph.publish(self.config.topics.grasp_events, {"data": json.dumps(event)})
        if event.get("type") in ("labelled", "placed"):
            section = event.get("highlighted_section") if event["type"] == "labelled" else 0
            self.graph.publish(self.config.topics.highlighted_section, {"data": section or 0})

    def _add_recorder_services(self, recorder: GraspRecorder) -> None:
        async def label(args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
            text = args.get("label")
            if not isinstance(text, str):
                raise ServiceFailure("'label' must be a string")
            grasp_id = args.get("grasp_id") or None
            try:
                result = await recorder.label(text, grasp_id if isinstance(grasp_id, str) else None)
            except ValueError as exc:
                raise ServiceFailure(str(exc)) from exc
            return {"success": True, "message": "labelled", **result}

        async def state(args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
            summary = recorder.state()
            if self.world is not None:
                summary["sim_time"] = self.world.sim_time
            return {"state": json.dumps(summary)}

        topics = self.config.topics
        self.graph.add_service(topics.label_service, "crowdgrasp/LabelGrasp", label, request_fields=("label", "grasp_id"))
        self.graph.add_service(topics.state_service, "crowdgrasp/GetState", state, control_only=False)

    async def stop(self) -> None:
        if self._watch is not None:
            self._watch_stop.set()
            await self._watch
        if self._heartbeat is not None:
            await self._heartbeat
        if self.server is not None:
            await self.server.close()
        if self.recorder is not None:
            await self.recorder.stop()
        if self.uploader is not None:
            await self.uploader.stop()
        if self.robot is not None:
            await self.robot.stop()
        if self.proxy is not None:
            await self.proxy.close()
        if self.ros2_robot is not None:
            await self.ros2_robot.stop()
        if self.ros2_graph is not None:
            await self.ros2_graph.close()
        if self.ros2_runtime is not None:
            await asyncio.to_thread(self.ros2_runtime.stop)
        if self.world is not None:
            await asyncio.to_thread(self.world.stop)
        if self.renderer is not None:
            await asyncio.to_thread(self.renderer.close)


def ros2_node_name(robot_id: str) -> str:
    """``crowdgrasp_bridge_<robot id>``, with what ROS 2 names do not allow as underscores."""
    return "crowdgrasp_bridge_" + re.sub(r"[^A-Za-z0-9_]", "_", robot_id)


async def run_bridge(config: BridgeConfig, stop: asyncio.Event, on_ready: Callable[[int], None] | None = None) -> None:
    """Run a bridge until ``stop`` is set; ``on_ready(port)`` is called once it listens."""
    bridge = Bridge(config)
    try:
        port = await bridge.start()
        log.info("bridge for robot:%s (%s) ready on ws://%s:%d", config.robot_id, config.kind, config.host, port)
        if on_ready is not None:
            on_ready(port)
        await stop.wait()
    finally:
        await bridge.stop()
