"""The grasp recorder's ``GraspSource`` on a ROS 2 robot, from its own DDS topics.

It mirrors ``proxy.RosGraspSource`` (the same observations from a robot's rosbridge): the gripper
pose comes from forward kinematics of ``/joint_states`` on ``/robot_description`` (tf2_msgs has no
wheel here), the gap and effort from the ``{side}_gripper_joint`` entries, the commanded gap from
the gripper command topic (whoever publishes on it), the pad forces from the pressure topic, and
each capture is the first head-Kinect PointCloud2 taken after the moment of capture, subscribed
only for the capture so the robot renders clouds only when they are needed.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
from typing import Any

import numpy as np

from robot_bridge.config import Ros2TopicTypes, TopicNames
from robot_bridge.pcd import unpack_rgb
from robot_bridge.perception import transform_points
from robot_bridge.recorder import ArmObservation, Capture
from robot_bridge.ros2.qos import describe, subscription_qos
from robot_bridge.ros2.robot_state import RobotState, command_qos, latched_qos, quiet_events, sensor_qos, stamp_of
from robot_bridge.ros2.runtime import Ros2Runtime
from robot_bridge.ros2.types import message_class

log = logging.getLogger(__name__)

PAD_CELLS = 22  # per finger tip, as pr2_msgs/PressureState
FRONT_CELLS = slice(7, 22)  # the 15 cells facing the object
PAD_RAW_PER_NEWTON = 1600.0  # fingertip_pressure's force_per_unit for the front cells
PRESSURE_STALE_S = 1.0  # older pressure than this: use the gripper joint's effort instead
ROBOT_STALE_S = 1.0  # no joint state for this long: the robot is gone, observe nothing
STAMP_TOLERANCE_S = 0.05
CLOSED_ON_SOMETHING_M = 0.003  # commanded gap this far below the actual one: the fingers are blocked (a grasp)
CLOUD_LINGER_S = 5.0  # the cloud subscription outlives the last closed gripper by this (placement comes 1 s after opening)
WARMER_PERIOD_S = 0.25  # a cloud stamped this much before the capture moment still counts (clock granularity)
_POINT_FIELD_FLOAT32 = 7
# the highlighted table section (1..6, 0: none) goes to the robot on DDS as the sim in the bridge takes it:
# transient-local, so a robot that (re)starts after the label draws the section still to be filled
HIGHLIGHT_TYPE = "std_msgs/msg/Int32"


class PointCloudError(ValueError):
    """A PointCloud2 that cannot be decoded as x, y, z (and rgb) float32 fields."""


def decode_point_cloud2(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) float64, colours (N,3) uint8) of the finite points of an rclpy sensor_msgs/PointCloud2."""
    fields = {field.name: field for field in msg.fields}
    for name in ("x", "y", "z"):
        if name not in fields or fields[name].datatype != _POINT_FIELD_FLOAT32:
            raise PointCloudError(f"PointCloud2 needs float32 fields x, y and z (has {', '.join(fields) or 'none'})")
    if msg.is_bigendian:
        raise PointCloudError("big-endian PointCloud2 is not supported")
    step, count = int(msg.point_step), int(msg.width) * int(msg.height)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if step <= 0 or len(data) < step * count:
        raise PointCloudError(f"PointCloud2 data holds {len(data)} bytes, not {count} points of {step}")
    records = data[: step * count].reshape(count, step)

    def column(name: str) -> np.ndarray:
        start = int(fields[name].offset)
        return records[:, start:start + 4].copy().view("<f4").reshape(-1)

    points = np.stack([column("x"), column("y"), column("z")], axis=1)
    rgb = fields.get("rgb") or fields.get("rgba")
    colours = unpack_rgb(column(rgb.name)) if rgb is not None else np.full((count, 3), 128, np.uint8)
    finite = np.all(np.isfinite(points), axis=1)
    return points[finite].astype(np.float64), colours[finite]


def cloud_qos(publishers: list[Any]) -> Any:
    """Reliable when every Kinect publisher offers it, else best-effort (a driver's usual offer).

    A cloud is megabytes in hundreds of fragments: best-effort loses the whole sample with any one
    fragment, which a loaded machine's full socket buffers do every time; reliable resends them."""
    return subscription_qos(publishers, depth=1) if publishers else sensor_qos(1)


class Ros2GraspSource:
    """Arm observations and head-camera captures of a ROS 2 robot (PR2 frames and names by default)."""

    arms: tuple[str, ...] = ("l", "r")
    base_frame = "base_link"
    tool_frame = "{side}_gripper_tool_frame"
    palm_frame = "{side}_gripper_palm_link"

    def __init__(self, runtime: Ros2Runtime, robot: RobotState, topics: TopicNames, types: Ros2TopicTypes,
                 capture_timeout_s: float = 15.0) -> None:
        self.runtime = runtime
        self.robot = robot
        self.topics = topics
        self.types = types
        self.capture_timeout_s = capture_timeout_s
        self.targets: dict[str, float] = {}
        self.forces: dict[str, tuple[float, tuple[float, float]]] = {}  # side -> (monotonic, (left, right) N)
        self._subscriptions: list[Any] = []
        self._waiters: list[tuple[float, asyncio.Future[Any]]] = []  # (capture moment, its cloud) on the event loop
        self._warm_until = 0.0  # time.monotonic() until which the cloud subscription is kept
        self._wake_warmer = asyncio.Event()
        self._warmer: asyncio.Task[None] | None = None
        self._highlight: Any = None  # the Int32 publisher of the highlighted section

    async def start(self) -> None:
        node, t = self.runtime.node, self.topics
        pressure_type = message_class(self.types.pressure)
        command_type = message_class(self.types.gripper_command)

        highlight_type = message_class(HIGHLIGHT_TYPE)

        def subscribe() -> None:
            self._highlight = node.create_publisher(highlight_type, t.highlighted_section, latched_qos())
            for side in self.arms:
                self._subscriptions.append(node.create_subscription(
                    pressure_type, t.side(t.pressure, side), lambda msg, side=side: self._on_pressure(side, msg), sensor_qos()))
                self._subscriptions.append(node.create_subscription(
                    command_type, t.side(t.gripper_command, side), lambda msg, side=side: self._on_command(side, msg),
                    command_qos()))

        await self.runtime.run(subscribe)
        self._warmer = asyncio.get_running_loop().create_task(self._keep_cloud_subscription(), name="ros2-cloud-subscription")

    async def stop(self) -> None:
        """Stop the cloud subscription's keeper; the long-lived subscriptions end with the runtime's node."""
        if self._warmer is not None:
            self._warmer.cancel()
            try:
                await self._warmer
            except asyncio.CancelledError:
                pass

    # -- rclpy thread ---------------------------------------------------------------------
    def _on_pressure(self, side: str, msg: Any) -> None:
        data = list(msg.data)
        if len(data) < 2 * PAD_CELLS:
            return

        def newtons(cells: list[int]) -> float:
            return float(sum(cells[FRONT_CELLS])) / PAD_RAW_PER_NEWTON

        self.forces[side] = (time.monotonic(), (newtons(data[:PAD_CELLS]), newtons(data[PAD_CELLS:2 * PAD_CELLS])))

    def _on_command(self, side: str, msg: Any) -> None:
        joint = self.topics.side(self.topics.gripper_joint, side)
        for name, position in zip(msg.name, msg.position):
            if name == joint:
                self.targets[side] = float(position)

    # -- GraspSource ------------------------------------------------------------------------
    def observe(self) -> dict[str, ArmObservation] | None:
        """None while the robot's joint states are stale: a dead robot's last reading is not a grasp."""
        if self.robot.age() > ROBOT_STALE_S:
            return None
        sample = self.robot.latest
        poses = self.robot.poses(self.base_frame, sample, [self.tool_frame.format(side=side) for side in self.arms])
        if sample is None or poses is None:
            return None
        out = {}
        now = time.monotonic()
        for side in self.arms:
            joint = self.topics.side(self.topics.gripper_joint, side)
            tool = poses.get(self.tool_frame.format(side=side))
            if tool is None or joint not in sample.positions:
                continue
            pressure = self.forces.get(side)
            if pressure is not None and now - pressure[0] <= PRESSURE_STALE_S:
                forces: tuple[float, float] | None = pressure[1]
            elif joint in sample.efforts:  # no pressure sensing: the gripper's effort, shared by the pads
                forces = (sample.efforts[joint], sample.efforts[joint])
            else:
                forces = None
            # no command seen yet (the bridge started after it): count the gripper as open, so that open
            # pads pressing on an object while the arm lowers are not taken for a grasp
            target = self.targets.get(side, math.inf)
            if target < sample.positions[joint] - CLOSED_ON_SOMETHING_M:
                self.keep_cloud_warm(CLOUD_LINGER_S)
            out[side] = ArmObservation(sample.stamp, sample.positions[joint], target, forces, tool[0], tool[1])
        return out or None

    async def capture(self) -> Capture | None:
        """The first head-Kinect cloud taken after now, in base_link, with the palm poses for the self-filter."""
        loop = asyncio.get_running_loop()
        waiter: tuple[float, asyncio.Future[Any]] = (time.time(), loop.create_future())
        self._waiters.append(waiter)
        self.keep_cloud_warm(CLOUD_LINGER_S)
        self._wake_warmer.set()
        try:
            msg = await asyncio.wait_for(waiter[1], self.capture_timeout_s)
        except TimeoutError:
            log.warning("no point cloud on %s within %.0f s (is the robot's Kinect driver running?)", self.topics.head_points,
                        self.capture_timeout_s)
            return None
        finally:
            self._waiters.remove(waiter)
        return await self._to_capture(msg)

    def keep_cloud_warm(self, seconds: float) -> None:
        """Keep the cloud subscription for at least ``seconds`` more: a capture is coming."""
        self._warm_until = max(self._warm_until, time.monotonic() + seconds)

    def _on_cloud(self, msg: Any) -> None:  # rclpy thread
        if self._waiters:
            self.runtime.call_in_loop(self._deliver_cloud, msg)

    def _deliver_cloud(self, msg: Any) -> None:  # event loop
        stamp = stamp_of(msg.header)
        for moment, future in self._waiters:
            if not future.done() and (stamp >= moment - STAMP_TOLERANCE_S or stamp == 0.0):
                future.set_result(msg)

    async def _keep_cloud_subscription(self) -> None:
        """Subscribe to the Kinect cloud only around grasps (the robot renders it only while subscribed).

        A cloud takes the robot a second or more to render and a big best-effort message can be
        lost on a loaded machine, so the stream starts when a gripper closes on something (see
        ``observe``), not at the capture, and lingers a few seconds after it opens (placement).
        """
        node, cloud_type, topic = self.runtime.node, message_class(self.types.head_points), self.topics.head_points
        subscription: Any = None
        while True:
            wanted = bool(self._waiters) or time.monotonic() < self._warm_until
            if wanted and subscription is None:
                def subscribe() -> tuple[Any, Any]:
                    qos = cloud_qos(node.get_publishers_info_by_topic(topic))
                    return node.create_subscription(cloud_type, topic, self._on_cloud, qos,
                                                    event_callbacks=quiet_events()), qos

                subscription, qos = await self.runtime.run(subscribe)
                log.info("subscribed to %s for grasp captures (%s)", topic, describe(qos))
            elif not wanted and subscription is not None:
                done, subscription = subscription, None
                await self.runtime.run(functools.partial(node.destroy_subscription, done))
                log.info("unsubscribed from %s (no grasp under way)", topic)
            self._wake_warmer.clear()
            try:
                await asyncio.wait_for(self._wake_warmer.wait(), WARMER_PERIOD_S)
            except TimeoutError:
                pass

    async def _to_capture(self, msg: Any) -> Capture | None:
        frame = str(msg.header.frame_id).lstrip("/")
        stamp = stamp_of(msg.header) or time.time()
        palms = [self.palm_frame.format(side=side) for side in self.arms]
        poses = self.robot.poses(self.base_frame, self.robot.sample_near(stamp), [frame, *palms])
        if poses is None or frame not in poses:
            log.warning("cannot place the cloud's frame %r in %s: %s", frame, self.base_frame,
                        "no robot description or joint states yet" if poses is None else "not a link of the robot description")
            return None
        try:
            points, colours = await asyncio.to_thread(decode_point_cloud2, msg)
        except PointCloudError as exc:
            log.warning("point cloud on %s unusable: %s", self.topics.head_points, exc)
            return None
        camera_position, camera_orientation = poses[frame]
        points = await asyncio.to_thread(transform_points, points, camera_position, camera_orientation)
        links = {name: poses[name] for name in palms if name in poses}
        return Capture(points, colours, frame, camera_position, camera_orientation, links, stamp)

    def set_highlight(self, section: int | None) -> None:
        """Tell the robot on DDS which table section to mark (0: none); the sim process draws it green.

        Called on the event loop; an rclpy publish only queues the sample for DDS, it does not wait."""
        if self._highlight is None:
            log.warning("no highlight publisher yet (the grasp source has not started): section %s not sent", section)
            return
        message = message_class(HIGHLIGHT_TYPE)()
        message.data = int(section or 0)
        self._highlight.publish(message)
