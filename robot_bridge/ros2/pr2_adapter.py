"""The browser's PR2 interface, served by the bridge in front of a ROS 2 PR2 (the simulated one over DDS).

The teleop page speaks the PR2's ROS 1 interface (``tf2_msgs/TFMessage``, ``Pr2GripperCommand``,
``PressureState``, ``JointControllerState``); none of those packages has a wheel here, so the
adapter registers them on the bridge's ``LocalGraph`` and translates to the standard types the
robot speaks on DDS (the map in docs/robot-link.md):

- ``/tf`` (moving joints, 20 Hz while subscribed) and ``/tf_static`` (latched) by forward kinematics
  of ``/joint_states`` on ``/robot_description``;
- ``/{s}_gripper_controller/command`` -> a ``sensor_msgs/JointState`` command on DDS;
- ``/{s}_gripper_controller/state`` from the joint states and the last command seen on DDS;
- ``/pressure/{s}_gripper_motor`` from ``std_msgs/Int16MultiArray``;
- ``/crowdgrasp/robot_description`` (service) from ``/robot_description``;
- pose goals, the head command and the goal status pass through with their own types.

When the robot's joint states stop (its process died), every client gets a ``status`` warning and
``/crowdgrasp/goal_status`` says ``robot_lost``; commands are refused with a clear error until the
robot is back, which the clients are told too. DDS subscriptions find the restarted robot by
themselves, and its transient-local description re-arrives and refreshes ``/tf_static``.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import time
from collections.abc import Callable
from typing import Any

from robot_bridge.config import Ros2TopicTypes, TopicNames
from robot_bridge.connection import ClientConnection
from robot_bridge.graph import LocalGraph, ServiceFailure
from robot_bridge.messages import header, number, read_pose_stamped, transform_stamped
from robot_bridge.ros2.convert import from_json
from robot_bridge.ros2.grasp_source import PAD_CELLS
from robot_bridge.ros2.kinematics import UrdfKinematics
from robot_bridge.ros2.robot_state import RobotState, command_qos, sensor_qos
from robot_bridge.ros2.runtime import Ros2Runtime
from robot_bridge.ros2.types import message_class

log = logging.getLogger(__name__)

SIDES = ("l", "r")
GRIPPER_STATE_HZ = 25.0
LOST_AFTER_S = 1.5  # no joint state for this long: the robot's graph is gone
WATCH_PERIOD_S = 0.25
Notify = Callable[[str, str], None]  # (level, message) to every connected client


class Pr2Adapter:
    """Registers the PR2's browser interface on ``graph`` and keeps it in step with the robot on DDS."""

    def __init__(self, runtime: Ros2Runtime, graph: LocalGraph, robot: RobotState, topics: TopicNames,
                 types: Ros2TopicTypes, tf_hz: float = 20.0, notify: Notify | None = None,
                 lost_after_s: float = LOST_AFTER_S) -> None:
        self.runtime = runtime
        self.graph = graph
        self.robot = robot
        self.topics = topics
        self.types = types
        self.tf_hz = tf_hz
        self.notify: Notify = notify or (lambda level, message: None)
        self.lost_after_s = lost_after_s
        self.connected = False  # the robot's joint states are arriving
        self.set_points: dict[str, float] = {}
        self._publishers: dict[str, Any] = {}
        self._subscriptions: list[Any] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._status_subscribers = 0

    # -- set-up -------------------------------------------------------------------------------
    async def start(self) -> None:
        self._register()
        await self.runtime.run(self._create_entities)
        self.robot.on_description(self._description_arrived)
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._every(1.0 / self.tf_hz, self._publish_tf), name="pr2-tf"),
                       loop.create_task(self._every(1.0 / GRIPPER_STATE_HZ, self._publish_gripper_states), name="pr2-gripper"),
                       loop.create_task(self._every(WATCH_PERIOD_S, self._watch_robot), name="pr2-watch")]

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except asyncio.CancelledError:
                pass
        # the DDS entities end with the runtime's node (see robot_state.quiet_events)

    def _register(self) -> None:
        g, t = self.graph, self.topics
        g.add_topic(t.tf, "tf2_msgs/TFMessage", robot_publishes=True)
        g.add_topic("/tf_static", "tf2_msgs/TFMessage", robot_publishes=True, latch=True)
        for side in SIDES:
            g.add_topic(t.side(t.pose_goal, side), "geometry_msgs/PoseStamped",
                        on_publish=functools.partial(self._pose_goal, side))
            g.add_topic(t.side(t.gripper_command, side), "pr2_controllers_msgs/Pr2GripperCommand",
                        on_publish=functools.partial(self._gripper_command, side))
            g.add_topic(t.side(t.pressure, side), "pr2_msgs/PressureState", robot_publishes=True)
            g.add_topic(t.side(t.gripper_state, side), "pr2_controllers_msgs/JointControllerState", robot_publishes=True)
        g.add_topic(t.head_command, "trajectory_msgs/JointTrajectory", on_publish=lambda msg, client: self._head_command(msg))
        g.add_topic(t.goal_status, "std_msgs/String", robot_publishes=True, on_subscribers=self._goal_status_subscribers)
        g.add_service(t.robot_description_service, "crowdgrasp/GetRobotDescription", self._robot_description,
                      control_only=False)

    def _create_entities(self) -> None:
        """On the runtime's worker thread: DDS publishers of the commands, subscriptions of the readings."""
        node, t, types = self.runtime.node, self.topics, self.types
        pose_type, head_type = message_class(types.pose_goal), message_class(types.head_command)
        command_type, pressure_type = message_class(types.gripper_command), message_class(types.pressure)
        status_type = message_class(types.goal_status)
        for side in SIDES:
            self._publishers[f"pose_{side}"] = node.create_publisher(pose_type, t.side(t.pose_goal, side), command_qos())
            self._publishers[f"gripper_{side}"] = node.create_publisher(command_type, t.side(t.gripper_command, side),
                                                                        command_qos())
            self._subscriptions.append(node.create_subscription(
                pressure_type, t.side(t.pressure, side), lambda msg, side=side: self._on_pressure(side, msg), sensor_qos()))
            self._subscriptions.append(node.create_subscription(
                command_type, t.side(t.gripper_command, side), lambda msg, side=side: self._on_command(side, msg),
                command_qos()))
        self._publishers["head"] = node.create_publisher(head_type, t.head_command, command_qos())
        self._subscriptions.append(node.create_subscription(status_type, t.goal_status, self._on_goal_status, command_qos()))

    async def _every(self, period: float, action: Callable[[], None]) -> None:
        """``action()`` on a fixed schedule: the time it takes (forward kinematics of every joint, on a busy
        loop) comes out of the wait, so 20 Hz stays 20 Hz; ticks missed while the loop was held are skipped."""
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            try:
                action()
            except Exception:  # noqa: BLE001 - one bad reading must not end the stream
                log.exception("PR2 adapter: %s failed", getattr(action, "__name__", action))
            due = max(due + period, loop.time())
            await asyncio.sleep(due - loop.time())

    # -- robot -> browser -------------------------------------------------------------------------
    def _description_arrived(self, kinematics: UrdfKinematics) -> None:
        """A (new) robot description: the fixed joints go out on the latched /tf_static."""
        sample = self.robot.latest
        stamp = sample.stamp if sample is not None else time.time()
        transforms = [transform_stamped(parent, child, pose[0].tolist(), pose[1].tolist(), stamp)
                      for parent, child, pose in kinematics.joint_poses({}, moving=False)]
        self.graph.publish("/tf_static", {"transforms": transforms})

    def _publish_tf(self) -> None:
        topic = self.topics.tf
        kinematics, sample = self.robot.kinematics, self.robot.latest
        if not self.graph.subscriber_count(topic) or kinematics is None or sample is None or not self.connected:
            return
        transforms = [transform_stamped(parent, child, pose[0].tolist(), pose[1].tolist(), sample.stamp)
                      for parent, child, pose in kinematics.joint_poses(sample.positions, moving=True)]
        self.graph.publish(topic, {"transforms": transforms})

    def _publish_gripper_states(self) -> None:
        sample = self.robot.latest
        if sample is None or not self.connected:
            return
        t = self.topics
        for side in SIDES:
            topic, joint = t.side(t.gripper_state, side), t.side(t.gripper_joint, side)
            if not self.graph.subscriber_count(topic) or joint not in sample.positions:
                continue
            gap = sample.positions[joint]
            set_point = self.set_points.get(side, gap)
            self.graph.publish(topic, {
                "header": header(f"{side}_gripper_palm_link", sample.stamp), "set_point": set_point, "process_value": gap,
                "process_value_dot": 0.0, "error": set_point - gap, "time_step": 1.0 / GRIPPER_STATE_HZ,
                "command": sample.efforts.get(joint, 0.0)})

    def _on_pressure(self, side: str, msg: Any) -> None:
        """rclpy thread: Int16MultiArray (left finger tip's 22 cells, then the right's) -> PressureState JSON."""
        topic = self.topics.side(self.topics.pressure, side)
        data = [int(v) for v in msg.data]
        if not self.graph.subscriber_count(topic) or len(data) < 2 * PAD_CELLS:
            return
        state = {"header": header(f"{side}_gripper_motor"), "l_finger_tip": data[:PAD_CELLS],
                 "r_finger_tip": data[PAD_CELLS:2 * PAD_CELLS]}
        self.runtime.call_in_loop(self.graph.publish, topic, state)

    def _on_command(self, side: str, msg: Any) -> None:
        """rclpy thread: any gripper command on the graph sets the controller state's set point."""
        joint = self.topics.side(self.topics.gripper_joint, side)
        for name, position in zip(msg.name, msg.position):
            if name == joint:
                self.set_points[side] = float(position)

    def _on_goal_status(self, msg: Any) -> None:
        self.runtime.call_in_loop(self.graph.publish, self.topics.goal_status, {"data": str(msg.data)})

    def _watch_robot(self) -> None:
        """Tell clients when the robot's joint states stop (its process died) and when they return."""
        alive = self.robot.age() <= self.lost_after_s
        if alive == self.connected:
            return
        self.connected = alive
        if alive:
            log.info("the robot's ROS 2 graph is back (%s arriving)", self.topics.joint_states)
            self.notify("warning", "the robot is back on the ROS 2 graph; commands are accepted again")
        else:
            log.warning("the robot's ROS 2 graph is gone: no %s for %.1f s", self.topics.joint_states, self.lost_after_s)
            # level error: it reaches every client at rosbridge's default status level
            self.notify("error", f"the robot is not on the ROS 2 graph (no {self.topics.joint_states} for "
                                   f"{self.lost_after_s:.1f} s); waiting for it to return")
        self.graph.publish(self.topics.goal_status, {"data": json.dumps({"state": "robot_back" if alive else "robot_lost"})})

    def _goal_status_subscribers(self, count: int) -> None:
        """A browser that subscribes while the robot is away is told at once: ``robot_lost`` is an event,
        not latched (a latched goal status would replay an old 'unreachable' to every newcomer)."""
        joined, self._status_subscribers = count > self._status_subscribers, count
        if joined and not self.connected:
            self.graph.publish(self.topics.goal_status, {"data": json.dumps({"state": "robot_lost"})})

    async def _robot_description(self, args: dict[str, Any], client: ClientConnection) -> dict[str, Any]:
        if self.robot.urdf is None:
            raise ServiceFailure(f"the robot has not published {self.topics.robot_description} yet")
        return {"urdf": self.robot.urdf}

    # -- browser -> robot -------------------------------------------------------------------------
    def _require_robot(self) -> None:
        if not self.connected:
            raise ValueError(f"the robot is not on the ROS 2 graph (no {self.topics.joint_states}); the command was not sent")

    def _pose_goal(self, side: str, msg: dict[str, Any], client: ClientConnection | None = None) -> None:
        read_pose_stamped(msg)  # the sim's checks: finite numbers, a non-zero quaternion
        self._require_robot()
        self._publishers[f"pose_{side}"].publish(from_json(self.types.pose_goal, msg))

    def _gripper_command(self, side: str, msg: dict[str, Any], client: ClientConnection | None = None) -> None:
        position = number(msg, "position")
        effort = number(msg, "max_effort") if "max_effort" in msg else -1.0
        self._require_robot()
        command = message_class(self.types.gripper_command)()
        command.header.stamp = self.runtime.node.get_clock().now().to_msg()
        command.name = [self.topics.side(self.topics.gripper_joint, side)]
        command.position = [position]
        command.effort = [effort]
        self.set_points[side] = position
        self._publishers[f"gripper_{side}"].publish(command)

    def _head_command(self, msg: dict[str, Any]) -> None:
        trajectory = from_json(self.types.head_command, msg)
        if not trajectory.points or len(trajectory.points[-1].positions) != len(trajectory.joint_names):
            raise ValueError("the last point needs one position per joint name")
        self._require_robot()
        self._publishers["head"].publish(trajectory)
