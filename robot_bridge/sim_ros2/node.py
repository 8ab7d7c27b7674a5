"""The node ``crowdgrasp_sim``: the simulated PR2's readings on DDS topics, its commands from them.

Threads: the physics thread only drops each snapshot into a one-slot mailbox (it never waits on DDS);
a publisher thread sends joint states and pressure from it; one thread per camera feed renders
while the feed has a subscriber; command callbacks run on the rclpy executor's threads.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, JointState, PointCloud2
from std_msgs.msg import Int16MultiArray, Int32, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from robot_bridge.config import BridgeConfig
from robot_bridge.messages import read_pose_stamped
from robot_bridge.sim.cameras import CAMERAS
from robot_bridge.sim.physics import SIDES, SimWorld
from robot_bridge.sim.robot import PRESSURE_HZ, SimBody
from robot_bridge.sim.scene import table_sections
from robot_bridge.sim.state import Snapshot
from robot_bridge.sim_ros2 import messages
from robot_bridge.sim_ros2.streams import FeedStream

log = logging.getLogger(__name__)

NODE_NAME = "crowdgrasp_sim"
KINECT_CLOUD_HZ = 1.0
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
SENSOR = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                    durability=DurabilityPolicy.VOLATILE)
# the Kinect cloud is megabytes in hundreds of fragments: best-effort drops the whole sample with one lost
# fragment (a loaded machine's socket buffers overflow), so it is reliable; depth 1 keeps only the latest
# (a best-effort subscriber matches it too)
CLOUD = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.VOLATILE)
# goals stream as fast as a marker is dragged: a queue of one keeps the latest and drops the rest
LATEST_GOAL = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)


class SimNode:
    """Puts a ``SimBody`` on an rclpy node; ``start()`` after the node exists, ``stop()`` before it goes."""

    def __init__(self, node: Node, config: BridgeConfig, world: SimWorld, renderer: Any) -> None:
        self.node = node
        self.config = config
        self.world = world
        self.body = SimBody(config, world, renderer, self._publish_goal_status)
        topics = config.topics
        self._joint_states = node.create_publisher(JointState, topics.joint_states, RELIABLE)
        self._description = node.create_publisher(String, topics.robot_description, LATCHED)
        self._goal_status = node.create_publisher(String, topics.goal_status, RELIABLE)
        self._pressure = {side: node.create_publisher(Int16MultiArray, topics.side(topics.pressure, side), RELIABLE)
                          for side in SIDES}
        for side in SIDES:
            node.create_subscription(PoseStamped, topics.side(topics.pose_goal, side),
                                     lambda msg, side=side: self._pose_goal(side, msg), LATEST_GOAL)
            node.create_subscription(JointState, topics.side(topics.gripper_command, side),
                                     lambda msg, side=side: self._gripper_command(side, msg), RELIABLE)
        node.create_subscription(JointTrajectory, topics.head_command, self._head_command, LATEST_GOAL)
        node.create_service(Trigger, topics.reset_service, self._reset_table)
        # the bridge's recorder marks where a labelled object goes; transient-local: a restarted sim draws it again
        node.create_subscription(Int32, topics.highlighted_section, self._highlight, LATCHED)
        self.streams = [self._camera_stream(camera, topic) for camera, topic in self._camera_topics().items()]
        self.streams.append(FeedStream("points", node.create_publisher(PointCloud2, topics.head_points, CLOUD),
                                       KINECT_CLOUD_HZ, self._render_cloud))
        self._mailbox: Snapshot | None = None
        self._mail = threading.Condition()
        self._stop = threading.Event()
        self._publisher_thread = threading.Thread(target=self._publish_states, name="sim-ros2-states", daemon=True)
        self._last_pressure = 0.0
        self.joint_states_sent = 0

    def _camera_topics(self) -> dict[str, str]:
        topics = self.config.topics
        return {"head": topics.head_rgb, **{f"{side}_forearm": topics.side(topics.forearm_rgb, side) for side in SIDES}}

    def _camera_stream(self, camera: str, topic: str) -> FeedStream:
        publisher = self.node.create_publisher(CompressedImage, topic, SENSOR)
        width, height = self.config.camera_width, self.config.camera_height
        frame_id = CAMERAS[camera].optical_frame

        def render() -> CompressedImage:
            snapshot = self.world.latest
            jpeg = self.body.renderer.jpeg(camera, width, height, snapshot)
            # stamped when drawn: the snapshot's time, so a frame and its joint states line up
            return messages.compressed_image(frame_id, jpeg, snapshot.wall_time)

        return FeedStream(camera, publisher, self.config.camera_fps, render)

    def _render_cloud(self) -> PointCloud2:
        capture = self.body.kinect_view_sync(in_base=False)
        finite = np.all(np.isfinite(capture.points), axis=1)
        return messages.point_cloud2(capture.sensor_frame, capture.points[finite], capture.colours[finite], capture.stamp)

    # -- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        self._description.publish(String(data=self.world.robot_urdf.read_text()))
        self._publisher_thread.start()
        for stream in self.streams:
            stream.start()
        self.world.add_listener(self._on_snapshot)

    def stop(self) -> None:
        self._stop.set()
        with self._mail:
            self._mail.notify_all()
        for stream in self.streams:
            stream.stop()
        if self._publisher_thread.is_alive():
            self._publisher_thread.join(5)
        self.body.close()

    # -- readings ---------------------------------------------------------------------------
    def _on_snapshot(self, snapshot: Snapshot) -> None:
        """Physics thread: leave the snapshot for the publisher thread and return at once."""
        with self._mail:
            self._mailbox = snapshot
            self._mail.notify()

    def _publish_states(self) -> None:
        while not self._stop.is_set():
            with self._mail:
                while self._mailbox is None and not self._stop.is_set():
                    self._mail.wait(0.5)
                snapshot, self._mailbox = self._mailbox, None
            if snapshot is None:
                continue
            try:
                self._send_states(snapshot)
            except Exception:  # noqa: BLE001 - a context shut down under us, or a bad value: say so, keep going
                if self._stop.is_set():
                    return
                log.exception("publishing the joint states failed")
                time.sleep(0.1)

    def _send_states(self, snapshot: Snapshot) -> None:
        names, positions, velocities, efforts = self.body.joint_arrays(snapshot)
        self._joint_states.publish(messages.joint_state(names, positions, velocities, efforts, snapshot.wall_time))
        self.joint_states_sent += 1
        if snapshot.wall_time - self._last_pressure >= 1.0 / PRESSURE_HZ:
            self._last_pressure = snapshot.wall_time
            for side in SIDES:
                self._pressure[side].publish(messages.pressure(*self.body.pressure_cells(snapshot, side)))

    def _publish_goal_status(self, status: dict[str, Any]) -> None:
        self._goal_status.publish(String(data=json.dumps(status)))

    # -- commands (executor threads) --------------------------------------------------------
    def _pose_goal(self, side: str, msg: PoseStamped) -> None:
        position, orientation = msg.pose.position, msg.pose.orientation
        as_dict = {"header": {"frame_id": msg.header.frame_id},
                   "pose": {"position": {"x": position.x, "y": position.y, "z": position.z},
                            "orientation": {"x": orientation.x, "y": orientation.y, "z": orientation.z, "w": orientation.w}}}
        try:
            frame, goal_position, goal_orientation = read_pose_stamped(as_dict)
            world, status = self.body.goal_in_world(side, frame, goal_position, goal_orientation)
        except ValueError as exc:
            log.warning("pose goal for the %s arm rejected: %s", side, exc)
            self._publish_goal_status({"arm": side, "frame": msg.header.frame_id, "state": "rejected", "error": str(exc)})
            return
        if not self.body.solve_and_move(side, world, status):
            log.info("pose goal for the %s arm unreachable within its joint limits", side)

    def _gripper_command(self, side: str, msg: JointState) -> None:
        joint = f"{side}_gripper_joint"
        if msg.name and joint not in msg.name:
            log.warning("gripper command for the %s arm names %s, not %s: ignored", side, list(msg.name), joint)
            return
        index = list(msg.name).index(joint) if msg.name else 0
        if len(msg.position) <= index:
            log.warning("gripper command for the %s arm has no position (the finger gap in m): ignored", side)
            return
        effort = float(msg.effort[index]) if len(msg.effort) > index else -1.0
        self.world.set_gripper(side, float(msg.position[index]), effort)

    def _head_command(self, msg: JointTrajectory) -> None:
        if not msg.points:
            log.warning("head command without points: ignored")
            return
        try:
            self.body.head_command(list(msg.joint_names), list(msg.points[-1].positions))
        except ValueError as exc:
            log.warning("head command rejected: %s", exc)

    def _highlight(self, msg: Int32) -> None:
        section = int(msg.data)
        if not 0 <= section <= len(table_sections()):
            log.warning("highlighted section %d is not one of the table's 1..%d (0: none): ignored", section,
                        len(table_sections()))
            return
        self.world.set_highlighted_section(section or None)

    def _reset_table(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = True
        response.message = self.body.reset_table()
        log.info("table reset requested over ROS 2")
        return response
