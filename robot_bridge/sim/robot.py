"""The simulated PR2: its behaviour (``SimBody``) and its place on the bridge's graph (``SimRobot``).

``SimBody`` turns physics snapshots into sensor readings and commands into physics goals, whatever
carries them; ``SimRobot`` puts it on the in-process rosbridge graph, and
``robot_bridge.sim_ros2`` puts the same body on a ROS 2 graph.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pybullet as p

from robot_bridge.config import BridgeConfig
from robot_bridge.connection import ClientConnection
from robot_bridge.graph import LocalGraph
from robot_bridge.messages import compressed_image, header, number, point_cloud2, read_pose_stamped, transform_stamped
from robot_bridge.perception import kinect_depth_noise, transform_points
from robot_bridge.recorder import ArmObservation, Capture
from robot_bridge.sim.cameras import CAMERAS, depth_to_points
from robot_bridge.sim.kinematics import ArmKinematics
from robot_bridge.sim.physics import SIDES, SimWorld
from robot_bridge.sim.state import Pose, Snapshot

log = logging.getLogger(__name__)

WORLD_FRAMES = ("", "world", "map", "odom_combined", "base_footprint")
PRESSURE_HZ = 25.0
MIN_GOAL_INTERVAL_S = 0.02  # pose goals faster than 50 Hz are coalesced to the latest
# pr2_gazebo's fingertip translator scales contact by force_per_unit; the 15 front cells read 1600/N
FRONT_CELLS = range(7, 22)
PRESSURE_PER_NEWTON = 1600.0


class SimBody:
    """The simulated PR2's readings and commands, independent of the transport that carries them.

    ``on_goal_status(status)`` is told of every pose goal's outcome (a dict with ``state``).
    """

    def __init__(self, config: BridgeConfig, world: SimWorld, renderer: Any,
                 on_goal_status: Callable[[dict[str, Any]], None]) -> None:
        self.config = config
        self.world = world
        self.renderer = renderer
        self.topics = config.topics
        self.kinematics = ArmKinematics(world.robot_urdf)
        self.on_goal_status = on_goal_status
        self._joint_names = [world.joint_names[j] for j in world.movable]
        self.arms: tuple[str, ...] = SIDES
        robot, client = world.scene.robot, world.client  # read once, before the physics thread runs
        self._parent_link = {j: p.getJointInfo(robot, j, physicsClientId=client)[16] for j in world.joint_names}

    def close(self) -> None:
        self.kinematics.close()

    # -- readings ---------------------------------------------------------------------------
    def joint_arrays(self, snapshot: Snapshot) -> tuple[list[str], list[float], list[float], list[float]]:
        """Names, positions, velocities and efforts of every movable joint, then the two gripper joints
        (position: the finger gap in m; effort: the mean pad force in N)."""
        movable = self.world.movable
        names = [*self._joint_names, "l_gripper_joint", "r_gripper_joint"]
        positions = [snapshot.joint_positions[j] for j in movable] + [snapshot.gripper_gaps["l"], snapshot.gripper_gaps["r"]]
        velocities = [snapshot.joint_velocities[j] for j in movable] + [0.0, 0.0]
        efforts = [snapshot.joint_efforts[j] for j in movable] + [sum(snapshot.finger_forces["l"]) / 2,
                                                                  sum(snapshot.finger_forces["r"]) / 2]
        return names, positions, velocities, efforts

    def pressure_cells(self, snapshot: Snapshot, side: str) -> tuple[list[int], list[int]]:
        """The 22 cells of the left finger tip and of the right, as pr2_msgs/PressureState reads them."""
        def pads(force: float) -> list[int]:
            values = [0] * 22
            for cell in FRONT_CELLS:
                values[cell] = int(min(force / len(FRONT_CELLS) * PRESSURE_PER_NEWTON, 10000))
            return values

        left, right = snapshot.finger_forces[side]
        return pads(left), pads(right)

    # -- commands ---------------------------------------------------------------------------
    def _frame_pose(self, frame: str, snapshot: Snapshot) -> Pose:
        if frame in WORLD_FRAMES:
            return ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        link = self.world.scene.links.get(frame)
        if link is None:
            raise ValueError(f"unknown frame '{frame}' (use base_link or another robot link)")
        return snapshot.link_poses[link]

    def goal_in_world(self, side: str, frame: str, position: np.ndarray, orientation: np.ndarray
                      ) -> tuple[tuple[Any, Any], dict[str, Any]]:
        """A pose goal in the world frame, and the status that describes it; ValueError for an unknown frame."""
        frame_pose = self._frame_pose(frame, self.world.latest)
        world = p.multiplyTransforms(frame_pose[0], frame_pose[1], position.tolist(), orientation.tolist())
        return world, {"arm": side, "frame": frame or "base_footprint", "position": position.tolist()}

    def solve_and_move(self, side: str, world: tuple[Any, Any], status: dict[str, Any]) -> bool:
        """Solve the arm's inverse kinematics and start the move; False when no joint solution reaches it."""
        snapshot = self.world.latest
        current = {j: snapshot.joint_positions[j] for j in self.world.movable}
        result = self.kinematics.solve(side, np.asarray(world[0]), np.asarray(world[1]), current)
        if result is None:
            self.on_goal_status({**status, "state": "unreachable"})
            return False
        self.world.set_arm_goal(side, result.joint_positions)
        self.on_goal_status({**status, "state": "accepted"})
        return True

    def head_command(self, names: list[Any], positions: list[Any]) -> None:
        """Point the head; ValueError for joints other than the head's or values that are not numbers."""
        if len(positions) != len(names):
            raise ValueError("the last point needs one position per joint name")
        values = dict(zip(names, positions))
        if set(values) - {"head_pan_joint", "head_tilt_joint"}:
            raise ValueError("head commands take head_pan_joint and head_tilt_joint only")
        current = self.world.latest
        pan = values.get("head_pan_joint", current.joint_positions[self.world.head_joints[0]])
        tilt = values.get("head_tilt_joint", current.joint_positions[self.world.head_joints[1]])
        pan, tilt = number({"v": pan}, "v"), number({"v": tilt}, "v")
        self.world.set_head(pan, tilt)

    def reset_table(self) -> str:
        """Re-deal the objects (on the physics thread); the message says what happened."""
        self.world.submit(self.world.scatter_objects)
        return "objects scattered in new random rest poses"

    # -- the Kinect -------------------------------------------------------------------------
    def kinect_view_sync(self, in_base: bool = True) -> Capture:
        """A full 640x480 Kinect view with depth noise, in base_link (or the optical frame); blocks."""
        snapshot = self.world.latest
        width, height = self.config.kinect_width, self.config.kinect_height
        rgb, depth = self.renderer.rgbd("head", width, height, snapshot)
        noisy = kinect_depth_noise(depth, np.random.default_rng())
        points = depth_to_points(noisy, CAMERAS["head"])
        colours = rgb.reshape(-1, 3)
        base = snapshot.link_poses[self.world.scene.links["base_link"]]
        inverse = p.invertTransform(*base)
        camera_world = snapshot.link_poses[self.world.scene.links[CAMERAS["head"].optical_frame]]
        camera_position, camera_orientation = p.multiplyTransforms(inverse[0], inverse[1], *camera_world)
        links: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for side in SIDES:
            name = f"{side}_gripper_palm_link"
            position, orientation = p.multiplyTransforms(inverse[0], inverse[1], *snapshot.link_poses[self.world.scene.links[name]])
            links[name] = (np.asarray(position), np.asarray(orientation))
        if in_base:
            points = transform_points(points, np.asarray(camera_position), np.asarray(camera_orientation))
        return Capture(points, colours, CAMERAS["head"].optical_frame, np.asarray(camera_position),
                       np.asarray(camera_orientation), links, snapshot.wall_time)

    async def kinect_view(self, in_base: bool = True) -> Capture:
        """``kinect_view_sync`` off the event loop: 300k points of numpy work must not stall control."""
        return await asyncio.to_thread(self.kinect_view_sync, in_base)

    # -- GraspSource ------------------------------------------------------------------------
    def observe(self) -> dict[str, ArmObservation] | None:
        snapshot = self.world.latest
        base = snapshot.link_poses[self.world.scene.links["base_link"]]
        inverse = p.invertTransform(*base)
        out = {}
        for side in SIDES:
            tool = snapshot.link_poses[self.world.scene.links[f"{side}_gripper_tool_frame"]]
            position, orientation = p.multiplyTransforms(inverse[0], inverse[1], *tool)
            out[side] = ArmObservation(snapshot.wall_time, snapshot.gripper_gaps[side], snapshot.gripper_targets[side],
                                       snapshot.finger_forces[side], np.asarray(position), np.asarray(orientation))
        return out

    async def capture(self) -> Capture | None:
        return await self.kinect_view(in_base=True)

    def set_highlight(self, section: int | None) -> None:
        self.world.set_highlighted_section(section)


class SimRobot(SimBody):
    """Connects a ``SimWorld`` (physics thread) and its renderer to the rosbridge graph (event loop)."""

    def __init__(self, config: BridgeConfig, world: SimWorld, renderer: Any, graph: LocalGraph) -> None:
        super().__init__(config, world, renderer, self._publish_goal_status)
        self.graph = graph
        self.loop: asyncio.AbstractEventLoop | None = None
        self._streams: dict[str, asyncio.Task[None]] = {}
        self._last_tf = 0.0
        self._last_pressure = 0.0
        self._last_goal: dict[str, float] = {}
        self._deferred_goals: dict[str, tuple[tuple[Any, Any], dict[str, Any], ClientConnection]] = {}
        self.camera_topics = {"head": self.topics.head_rgb}
        for side in SIDES:
            self.camera_topics[f"{side}_forearm"] = self.topics.side(self.topics.forearm_rgb, side)
        self._register()

    # -- graph ------------------------------------------------------------------------------
    def _register(self) -> None:
        g, t = self.graph, self.topics
        g.add_topic(t.joint_states, "sensor_msgs/JointState", robot_publishes=True)
        g.add_topic(t.tf, "tf2_msgs/TFMessage", robot_publishes=True)
        g.add_topic("/tf_static", "tf2_msgs/TFMessage", robot_publishes=True, latch=True)
        for camera, topic in self.camera_topics.items():
            g.add_topic(topic, "sensor_msgs/CompressedImage", robot_publishes=True,
                        on_subscribers=functools.partial(self._camera_subscribers, camera))
        g.add_topic(t.head_points, "sensor_msgs/PointCloud2", robot_publishes=True,
                    on_subscribers=lambda count: self._camera_subscribers("points", count))
        for side in SIDES:
            self._register_arm(side)
        g.add_topic(t.head_command, "trajectory_msgs/JointTrajectory", on_publish=lambda msg, client: self._head_command(msg))
        g.add_topic(t.goal_status, "std_msgs/String", robot_publishes=True)
        g.add_topic(t.grasp_events, "std_msgs/String", robot_publishes=True)
        g.add_topic(t.highlighted_section, "std_msgs/Int32", robot_publishes=True, latch=True)
        g.add_service(t.robot_description_service, "crowdgrasp/GetRobotDescription", self._robot_description, control_only=False)
        g.add_service(t.reset_service, "std_srvs/Trigger", self._reset_table)

    def _register_arm(self, side: str) -> None:
        g, t = self.graph, self.topics
        g.add_topic(t.side(t.pose_goal, side), "geometry_msgs/PoseStamped",
                    on_publish=lambda msg, client: self._pose_goal(side, msg, client))
        g.add_topic(t.side(t.gripper_command, side), "pr2_controllers_msgs/Pr2GripperCommand",
                    on_publish=lambda msg, client: self._gripper_command(side, msg))
        g.add_topic(t.side(t.pressure, side), "pr2_msgs/PressureState", robot_publishes=True)
        g.add_topic(t.side(t.gripper_state, side), "pr2_controllers_msgs/JointControllerState", robot_publishes=True)

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.graph.publish("/tf_static", {"transforms": self._transforms(self.world.latest, static=True)})
        self.graph.publish(self.topics.highlighted_section, {"data": 0})
        self.world.add_listener(self._on_snapshot)

    async def stop(self) -> None:
        for task in self._streams.values():
            task.cancel()
        for task in self._streams.values():
            try:
                await task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - shutting down
                pass
        self.close()

    def _on_snapshot(self, snapshot: Snapshot) -> None:
        """Physics thread: hand state to the event loop only for topics somebody reads."""
        assert self.loop is not None
        g, t = self.graph, self.topics
        if g.subscriber_count(t.joint_states):
            self.loop.call_soon_threadsafe(g.publish, t.joint_states, self._joint_state(snapshot))
        if g.subscriber_count(t.tf) and snapshot.wall_time - self._last_tf >= 1.0 / self.config.tf_hz:
            self._last_tf = snapshot.wall_time
            self.loop.call_soon_threadsafe(lambda: g.publish(t.tf, {"transforms": self._transforms(snapshot, static=False)}))
        if snapshot.wall_time - self._last_pressure >= 1.0 / PRESSURE_HZ:
            self._last_pressure = snapshot.wall_time
            for side in SIDES:
                topic = t.side(t.pressure, side)
                if g.subscriber_count(topic):
                    self.loop.call_soon_threadsafe(g.publish, topic, self._pressure(snapshot, side))
                topic = t.side(t.gripper_state, side)
                if g.subscriber_count(topic):
                    state = {"header": header(f"{side}_gripper_palm_link", snapshot.wall_time),
                             "set_point": snapshot.gripper_targets[side], "process_value": snapshot.gripper_gaps[side],
                             "process_value_dot": 0.0, "error": snapshot.gripper_targets[side] - snapshot.gripper_gaps[side],
                             "time_step": 1.0 / PRESSURE_HZ, "command": sum(snapshot.finger_forces[side]) / 2}
                    self.loop.call_soon_threadsafe(g.publish, topic, state)

    def _joint_state(self, snapshot: Snapshot) -> dict[str, Any]:
        names, positions, velocities, efforts = self.joint_arrays(snapshot)
        return {"header": header("", snapshot.wall_time), "name": names, "position": positions, "velocity": velocities,
                "effort": efforts}

    def _transforms(self, snapshot: Snapshot, static: bool) -> list[dict[str, Any]]:
        """Parent-to-child transforms of the URDF tree: fixed joints on /tf_static, moving ones on /tf."""
        out = []
        for joint in self.world.joint_names:
            info_static = joint not in self.world.movable
            if info_static != static:
                continue
            parent = self._parent_link[joint]
            child_pose = snapshot.link_poses[joint]
            parent_pose: Pose = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)) if parent < 0 else snapshot.link_poses[parent]
            inverse = p.invertTransform(*parent_pose)
            position, orientation = p.multiplyTransforms(inverse[0], inverse[1], *child_pose)
            out.append(transform_stamped(self.world.link_names[parent], self.world.link_names[joint], position, orientation,
                                         snapshot.wall_time))
        return out

    def _pressure(self, snapshot: Snapshot, side: str) -> dict[str, Any]:
        left, right = self.pressure_cells(snapshot, side)
        return {"header": header(f"{side}_gripper_motor", snapshot.wall_time), "l_finger_tip": left, "r_finger_tip": right}

    # -- commands ---------------------------------------------------------------------------
    def _publish_goal_status(self, status: dict[str, Any]) -> None:
        self.graph.publish(self.topics.goal_status, {"data": json.dumps(status)})

    def _pose_goal(self, side: str, msg: dict[str, Any], client: ClientConnection) -> None:
        """Check the goal now; solve it now, or (when goals stream faster than MIN_GOAL_INTERVAL_S,
        as a dragged marker can) coalesce to the latest, so a flood of goals cannot hog the loop."""
        frame, position, orientation = read_pose_stamped(msg)
        world, status = self.goal_in_world(side, frame, position, orientation)
        now = time.monotonic()
        if side not in self._deferred_goals and now - self._last_goal.get(side, 0.0) >= MIN_GOAL_INTERVAL_S:
            self._last_goal[side] = now
            if not self.solve_and_move(side, world, status):
                raise ValueError("pose unreachable for the arm within its joint limits")
            return
        if side not in self._deferred_goals:
            delay = max(MIN_GOAL_INTERVAL_S - (now - self._last_goal.get(side, 0.0)), 0.0)
            asyncio.get_running_loop().call_later(delay, self._run_deferred_goal, side)
        self._deferred_goals[side] = (world, status, client)

    def _run_deferred_goal(self, side: str) -> None:
        world, status, client = self._deferred_goals.pop(side)
        self._last_goal[side] = time.monotonic()
        if not self.solve_and_move(side, world, status):
            client.status("error", f"pose goal for the {side} arm unreachable within its joint limits")

    def _gripper_command(self, side: str, msg: dict[str, Any]) -> None:
        position = number(msg, "position")
        effort = number(msg, "max_effort") if "max_effort" in msg else -1.0
        self.world.set_gripper(side, position, effort)

    def _head_command(self, msg: dict[str, Any]) -> None:
        names, points = msg.get("joint_names"), msg.get("points")
        if not isinstance(names, list) or not isinstance(points, list) or not points:
            raise ValueError("expected trajectory_msgs/JointTrajectory with joint_names and points")
        positions = points[-1].get("positions") if isinstance(points[-1], dict) else None
        if not isinstance(positions, list):
            raise ValueError("the last point needs one position per joint name")
        self.head_command(names, positions)

    async def _robot_description(self, args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
        return {"urdf": self.world.robot_urdf.read_text()}

    async def _reset_table(self, args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
        return {"success": True, "message": self.reset_table()}

    # -- cameras ----------------------------------------------------------------------------
    def _camera_subscribers(self, camera: str, count: int) -> None:
        """Render a feed only while somebody watches it."""
        task = self._streams.get(camera)
        if count > 0 and (task is None or task.done()):
            stream = self._stream_points() if camera == "points" else self._stream_camera(camera)
            self._streams[camera] = asyncio.get_running_loop().create_task(stream, name=f"camera-{camera}")
        elif count == 0 and task is not None:
            task.cancel()
            self._streams.pop(camera, None)

    async def _stream_camera(self, camera: str) -> None:
        topic = self.camera_topics[camera]
        frame_id = CAMERAS[camera].optical_frame
        period = 1.0 / self.config.camera_fps
        width, height = self.config.camera_width, self.config.camera_height
        next_due = time.monotonic()
        while True:
            snapshot = self.world.latest
            try:
                jpeg = await self.renderer.jpeg_async(camera, width, height, snapshot)
            except RuntimeError as exc:
                log.error("rendering %s failed: %s", camera, exc)
                await asyncio.sleep(1.0)
                continue
            self.graph.publish(topic, compressed_image(frame_id, jpeg, snapshot.wall_time))
            next_due = max(next_due + period, time.monotonic())
            await asyncio.sleep(max(next_due - time.monotonic(), 0.0))

    async def _stream_points(self) -> None:
        """The Kinect's registered cloud (in its optical frame) at 1 Hz, as Gazebo's PR2 publishes it."""
        while True:
            started = time.monotonic()
            capture = await self.kinect_view(in_base=False)
            finite = np.all(np.isfinite(capture.points), axis=1)
            self.graph.publish(self.topics.head_points, point_cloud2(capture.sensor_frame, capture.points[finite],
                                                                     capture.colours[finite], capture.stamp))
            await asyncio.sleep(max(1.0 - (time.monotonic() - started), 0.05))
