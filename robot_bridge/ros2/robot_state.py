"""A ROS 2 robot's joint positions and kinematic model, from its ``/joint_states`` and ``/robot_description``.

Shared by the PR2 adapter (``/tf`` for browsers) and the grasp source (the gripper pose): both need
forward kinematics, which replaces ``/tf`` here because tf2_msgs has no wheel. The subscriptions are
DDS ones, so they reconnect by themselves when the robot's process restarts; the description is
transient-local, so a restarted robot's URDF arrives again without asking.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from robot_bridge.config import Ros2TopicTypes, TopicNames
from robot_bridge.ros2.kinematics import Pose, UrdfError, UrdfKinematics
from robot_bridge.ros2.runtime import Ros2Runtime
from robot_bridge.ros2.types import message_class

log = logging.getLogger(__name__)

HISTORY = 300  # joint samples kept (3 s at 100 Hz): a point cloud is matched to the pose it was taken at


@dataclass(frozen=True)
class JointSample:
    stamp: float  # header stamp, epoch seconds (the robot's clock; wall time on the sim)
    received: float  # time.monotonic() on arrival
    positions: dict[str, float]
    efforts: dict[str, float]


def stamp_of(header: Any) -> float:
    """A ROS 2 std_msgs/Header's stamp as epoch seconds (0 when unset)."""
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


def sensor_qos(depth: int = 5) -> Any:
    """Best-effort, volatile: matches both reliable and best-effort publishers of sensor streams."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos() -> Any:
    """Reliable, transient-local, depth 1: what robot_state_publisher offers ``/robot_description`` with."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def quiet_events() -> Any:
    """Event callbacks for a subscription destroyed while the executor spins.

    rclpy 9.1's executor keeps a QoS event handler in its wait set after failing to enter it (its
    destruction was requested) and then raises InvalidHandle, which ends ``spin()``; a subscription
    without event handlers is skipped safely. Long-lived entities keep the default handlers (they
    log incompatible QoS) and are never destroyed before the node.
    """
    from rclpy.event_handler import SubscriptionEventCallbacks

    return SubscriptionEventCallbacks(use_default_callbacks=False)


def command_qos() -> Any:
    """Reliable, volatile, depth 10: what controllers subscribe their command topics with."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class RobotState:
    """Latest joint states (with a short history) and the URDF's kinematics, updated from rclpy's thread."""

    def __init__(self, runtime: Ros2Runtime, topics: TopicNames, types: Ros2TopicTypes) -> None:
        self.runtime = runtime
        self.topics = topics
        self.types = types
        self.urdf: str | None = None
        self.kinematics: UrdfKinematics | None = None
        self.latest: JointSample | None = None
        self._history: collections.deque[JointSample] = collections.deque(maxlen=HISTORY)
        self._lock = threading.Lock()
        self._subscriptions: list[Any] = []
        self._description_listeners: list[Callable[[UrdfKinematics], None]] = []

    async def start(self) -> None:
        joint_state_type = message_class(self.types.joint_states)
        description_type = message_class(self.types.robot_description)
        node = self.runtime.node

        def subscribe() -> None:
            self._subscriptions.append(node.create_subscription(
                joint_state_type, self.topics.joint_states, self._on_joint_state, sensor_qos(10)))
            self._subscriptions.append(node.create_subscription(
                description_type, self.topics.robot_description, self._on_description, latched_qos()))

        await self.runtime.run(subscribe)

    async def stop(self) -> None:
        """Stop listening; the subscriptions themselves end with the runtime's node (see ``quiet_events``)."""
        self._description_listeners.clear()

    def on_description(self, listener: Callable[[UrdfKinematics], None]) -> None:
        """``listener(kinematics)`` on the event loop each time a (new) robot description arrives."""
        self._description_listeners.append(listener)
        if self.kinematics is not None:
            self.runtime.call_in_loop(listener, self.kinematics)

    # -- rclpy thread ---------------------------------------------------------------------
    def _on_joint_state(self, msg: Any) -> None:
        names = list(msg.name)
        positions = dict(zip(names, (float(v) for v in msg.position)))
        efforts = dict(zip(names, (float(v) for v in msg.effort)))
        stamp = stamp_of(msg.header) or time.time()
        sample = JointSample(stamp, time.monotonic(), positions, efforts)
        with self._lock:
            if self.latest is not None:  # a robot may publish its joints in several messages
                sample = JointSample(stamp, sample.received, {**self.latest.positions, **positions},
                                     {**self.latest.efforts, **efforts})
            self.latest = sample
            self._history.append(sample)

    def _on_description(self, msg: Any) -> None:
        text = str(msg.data)
        if text == self.urdf:
            return
        try:
            kinematics = UrdfKinematics(text)
        except UrdfError as exc:
            log.error("the robot's %s cannot be used: %s", self.topics.robot_description, exc)
            return
        log.info("robot description received on %s: %d links, root %s", self.topics.robot_description,
                 len(kinematics.links), kinematics.root)
        self.urdf, self.kinematics = text, kinematics
        for listener in self._description_listeners:
            self.runtime.call_in_loop(listener, kinematics)

    # -- readers (any thread) -------------------------------------------------------------
    def age(self) -> float:
        """Seconds since the last joint state arrived (infinite before the first)."""
        latest = self.latest
        return time.monotonic() - latest.received if latest is not None else float("inf")

    def sample_near(self, stamp: float) -> JointSample | None:
        """The joint sample whose stamp is nearest ``stamp`` (the latest if the history is empty)."""
        with self._lock:
            history = list(self._history)
        if not history:
            return self.latest
        return min(history, key=lambda sample: abs(sample.stamp - stamp))

    def poses(self, frame: str, sample: JointSample | None = None, links: Iterable[str] | None = None) -> dict[str, Pose] | None:
        """The links' poses (default: all) in ``frame`` at ``sample`` (default: the latest), or None before
        both inputs arrived."""
        kinematics, sample = self.kinematics, sample or self.latest
        if kinematics is None or sample is None:
            return None
        try:
            return kinematics.link_poses(sample.positions, frame, links)
        except UrdfError:
            log.warning("frame %s is not in the robot description", frame)
            return None
