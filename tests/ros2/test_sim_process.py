"""``crowdgrasp sim --ros2`` in its own process on real DDS, talked to by plain rclpy nodes only.

One sim process serves the module (it takes seconds to load the objects); the restart test, last,
kills it and starts another.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot_bridge.bench import children, cpu_seconds
from robot_bridge.ros2.grasp_source import decode_point_cloud2
from robot_bridge.ros2.kinematics import UrdfKinematics
from robot_bridge.ros2.robot_state import quiet_events
from robot_bridge.sim.scene import TABLE_TOP_Z, table_sections
from tests.conftest import stop_process
from tests.ros2.conftest import DOMAIN_ID, Probe

pytest.importorskip("rclpy")

CAMERA_FPS = 10.0  # not the default 15, so the test sees the flag take effect
HEAD_CAMERA = "/head_mount_kinect/rgb/image_raw/compressed"
KINECT_FRAME = "head_mount_kinect_rgb_optical_frame"
ARM_JOINTS = [f"l_{n}_joint" for n in ("shoulder_pan", "shoulder_lift", "upper_arm_roll", "elbow_flex", "forearm_roll",
                                      "wrist_flex", "wrist_roll")]


class SimProcess:
    """``crowdgrasp sim --ros2`` on this run's domain; its log kept for failure messages."""

    def __init__(self, spool: Path) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "crowdgrasp.cli", "sim", "--ros2", "--domain-id", str(DOMAIN_ID), "--seed", "3",
             "--spool-dir", str(spool), "--camera-fps", str(CAMERA_FPS)],
            stderr=subprocess.PIPE, text=True, env=dict(os.environ),
        )
        self.log: list[str] = []
        self._ready = threading.Event()
        threading.Thread(target=self._drain, daemon=True).start()
        if not self._ready.wait(90):
            stop_process(self.process)
            raise RuntimeError("the sim did not get ready:\n" + "".join(self.log[-30:]))

    def _drain(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            self.log.append(line)
            if re.search(r"simulated PR2 ready as ROS 2 node", line):
                self._ready.set()

    def render_cpu_s(self) -> float:
        """CPU seconds of the render process (the sim's only child)."""
        return sum(cpu_seconds(pid) for pid in children(self.process.pid))

    def render_idle_within(self, timeout: float) -> bool:
        """True once the render process has used under 0.02 CPU s in a whole second, within ``timeout``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            before = self.render_cpu_s()
            time.sleep(1.0)
            if self.render_cpu_s() - before < 0.02:
                return True
        return False

    def stop(self) -> None:
        stop_process(self.process)


class Inbox:
    """Messages of one subscription, with arrival times (monotonic)."""

    def __init__(self) -> None:
        self.items: list[tuple[float, Any]] = []
        self._lock = threading.Lock()

    def __call__(self, message: Any) -> None:
        with self._lock:
            self.items.append((time.monotonic(), message))

    def since(self, start: float) -> list[Any]:
        with self._lock:
            return [m for t, m in self.items if t >= start]

    @property
    def latest(self) -> Any:
        with self._lock:
            return self.items[-1][1] if self.items else None


def wait_until(predicate: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimProcess]:
    process = SimProcess(tmp_path_factory.mktemp("sim-ros2"))
    process.render_idle_within(60)  # its render process has loaded the scene: the tests start on a settled sim
    yield process
    process.stop()


@pytest.fixture(scope="module")
def probe() -> Iterator[Probe]:
    node = Probe("sim_probe", DOMAIN_ID)
    yield node
    node.close()


@pytest.fixture(scope="module")
def joint_states(sim: SimProcess, probe: Probe) -> Inbox:
    from sensor_msgs.msg import JointState

    inbox = Inbox()
    probe.node.create_subscription(JointState, "/joint_states", inbox, 10)
    wait_until(lambda: inbox.latest, 20, "the first /joint_states")
    return inbox


@pytest.fixture(scope="module")
def goal_status(sim: SimProcess, probe: Probe) -> Inbox:
    from std_msgs.msg import String

    inbox = Inbox()
    probe.node.create_subscription(String, "/crowdgrasp/goal_status", inbox, 10)
    return inbox


@pytest.fixture(scope="module")
def kinematics(sim: SimProcess, probe: Probe) -> UrdfKinematics:
    """Forward kinematics of the URDF the sim publishes on the latched /robot_description."""
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from std_msgs.msg import String

    description = Inbox()  # subscribes after the sim published: transient-local still delivers it
    probe.node.create_subscription(String, "/robot_description", description,
                                   QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    return UrdfKinematics(wait_until(lambda: description.latest, 10, "/robot_description").data)


def positions(message: Any) -> dict[str, float]:
    return dict(zip(message.name, message.position))


def wait_still(inbox: Inbox, joints: list[str], timeout: float = 10.0) -> dict[str, float]:
    """Joint positions once ``joints`` have not moved for 0.3 s."""
    deadline = time.monotonic() + timeout
    previous, still_since = None, time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        current = positions(inbox.latest)
        values = np.array([current[j] for j in joints])
        if previous is None or np.max(np.abs(values - previous)) > 1e-4:
            still_since = time.monotonic()
        elif time.monotonic() - still_since > 0.3:
            return current
        previous = values
    raise AssertionError(f"{joints} still moving after {timeout} s")


def publisher_matched(publisher: Any, timeout: float = 10.0) -> None:
    wait_until(lambda: publisher.get_subscription_count() > 0, timeout, f"the sim to subscribe to {publisher.topic_name}")


def test_joint_states_come_at_about_100_hz_naming_every_urdf_joint_and_both_gripper_gaps(
        joint_states: Inbox, kinematics: UrdfKinematics) -> None:
    # 120 Hz nominal (every second step of the 240 Hz physics); the real-time physics falls behind
    # while other jobs load the 2 cores, so the best of five 1 s windows, and a wide lower bound
    rates = []
    for _ in range(5):
        start = time.monotonic()
        time.sleep(1.0)
        messages = joint_states.since(start)
        rates.append(len(messages))
        if 90 <= rates[-1] <= 140:
            break
    assert all(rate <= 140 for rate in rates) and max(rates) >= 50, f"{rates} Hz"
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in messages]
    assert abs(stamps[-1] - time.time()) < 1.0, "stamps are wall-clock time"
    names = set(messages[-1].name)
    assert set(kinematics.moving_joints) <= names
    assert {"l_gripper_joint", "r_gripper_joint"} <= names
    gap = positions(messages[-1])["l_gripper_joint"]
    assert 0.07 < gap <= 0.091, "the grippers start open (gap in m)"


def test_a_pose_goal_moves_the_tool_frame_there(probe: Probe, joint_states: Inbox, goal_status: Inbox,
                                                kinematics: UrdfKinematics) -> None:
    from geometry_msgs.msg import PoseStamped

    publisher = probe.node.create_publisher(PoseStamped, "/l_arm_pose_goal", 10)
    publisher_matched(publisher)
    goal = PoseStamped()
    goal.header.frame_id = "base_link"
    goal.pose.position.x, goal.pose.position.y, goal.pose.position.z = 0.55, 0.2, 0.75
    goal.pose.orientation.y, goal.pose.orientation.w = 0.7071068, 0.7071068  # fingers pointing down
    sent = time.monotonic()
    publisher.publish(goal)
    status = wait_until(lambda: [json.loads(m.data) for m in goal_status.since(sent)], 5, "the goal status")[0]
    assert status["state"] == "accepted" and status["arm"] == "l"
    wait_until(lambda: any(abs(positions(m)["l_shoulder_pan_joint"] - positions(joint_states.since(sent)[0])
                                   ["l_shoulder_pan_joint"]) > 1e-3 for m in joint_states.since(sent)), 5, "the arm to move")
    reached = wait_still(joint_states, ARM_JOINTS)
    position, orientation = kinematics.link_poses(reached, frame="base_link")["l_gripper_tool_frame"]
    assert np.linalg.norm(position - [0.55, 0.2, 0.75]) < 0.02, position
    error = (Rotation.from_quat(orientation).inv() * Rotation.from_quat([0, 0.7071068, 0, 0.7071068])).magnitude()
    assert error < 0.1, f"orientation off by {error:.2f} rad"


def test_goals_out_of_reach_or_in_unknown_frames_are_reported_not_obeyed(probe: Probe, goal_status: Inbox) -> None:
    from geometry_msgs.msg import PoseStamped

    publisher = probe.node.create_publisher(PoseStamped, "/r_arm_pose_goal", 10)
    publisher_matched(publisher)
    far = PoseStamped()
    far.header.frame_id = "base_link"
    far.pose.position.x, far.pose.orientation.w = 3.0, 1.0
    sent = time.monotonic()
    publisher.publish(far)
    status = wait_until(lambda: [json.loads(m.data) for m in goal_status.since(sent)], 5, "the goal status")[0]
    assert status == {"arm": "r", "frame": "base_link", "position": [3.0, 0.0, 0.0], "state": "unreachable"}
    nowhere = PoseStamped()
    nowhere.header.frame_id = "no_such_link"
    nowhere.pose.orientation.w = 1.0
    sent = time.monotonic()
    publisher.publish(nowhere)
    status = wait_until(lambda: [json.loads(m.data) for m in goal_status.since(sent)], 5, "the goal status")[0]
    assert status["state"] == "rejected" and "unknown frame 'no_such_link'" in status["error"]


def test_a_gripper_command_closes_the_gap_and_opens_it_again(probe: Probe, joint_states: Inbox) -> None:
    from sensor_msgs.msg import JointState

    publisher = probe.node.create_publisher(JointState, "/r_gripper_controller/command", 10)
    publisher_matched(publisher)
    publisher.publish(JointState(name=["r_gripper_joint"], position=[0.0], effort=[50.0]))
    wait_until(lambda: positions(joint_states.latest)["r_gripper_joint"] < 0.005, 5, "the gripper to close")
    publisher.publish(JointState(name=["r_gripper_joint"], position=[0.08], effort=[-1.0]))
    wait_until(lambda: positions(joint_states.latest)["r_gripper_joint"] > 0.075, 5, "the gripper to open")


def test_a_head_command_turns_the_head(probe: Probe, joint_states: Inbox) -> None:
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    publisher = probe.node.create_publisher(JointTrajectory, "/head_traj_controller/command", 10)
    publisher_matched(publisher)
    publisher.publish(JointTrajectory(joint_names=["head_pan_joint", "head_tilt_joint"],
                                      points=[JointTrajectoryPoint(positions=[0.3, 0.9])]))
    wait_until(lambda: abs(positions(joint_states.latest)["head_pan_joint"] - 0.3) < 0.01, 5, "the head to pan")
    publisher.publish(JointTrajectory(joint_names=["head_pan_joint", "head_tilt_joint"],
                                      points=[JointTrajectoryPoint(positions=[0.0, 1.0])]))
    wait_until(lambda: abs(positions(joint_states.latest)["head_pan_joint"]) < 0.01, 5, "the head to come back")


def test_pressure_comes_at_25_hz_as_two_finger_tips_of_22_cells(probe: Probe, joint_states: Inbox) -> None:
    from std_msgs.msg import Int16MultiArray

    inbox = Inbox()
    probe.node.create_subscription(Int16MultiArray, "/pressure/l_gripper_motor", inbox, 10)
    wait_until(lambda: inbox.latest, 10, "the pressure")
    start = time.monotonic()
    time.sleep(1.0)
    rate = len(inbox.since(start))
    assert 15 <= rate <= 30, f"{rate} Hz"  # wall-clock gated on the physics snapshots: slower when they are
    message = inbox.latest
    assert len(message.data) == 44
    assert [(d.label, d.size, d.stride) for d in message.layout.dim] == [("finger", 2, 44), ("cell", 22, 22)]


def test_camera_frames_come_only_while_subscribed_at_about_the_configured_fps(sim: SimProcess, probe: Probe) -> None:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CompressedImage

    # the render process loads its scene after the sim reports ready (seconds on a loaded machine):
    # it must then fall idle, and stay so, while nobody watches
    assert sim.render_idle_within(30), "nothing is rendered while nobody watches"
    inbox = Inbox()
    subscription = probe.node.create_subscription(CompressedImage, HEAD_CAMERA, inbox,
                                                  QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
                                                  event_callbacks=quiet_events())  # destroyed while the probe spins
    wait_until(lambda: inbox.latest, 10, "the first frame")
    start = time.monotonic()
    time.sleep(2.0)
    fps = len(inbox.since(start)) / 2.0
    # never above the set rate; below it only as far as a loaded 2-core machine slows the renderer
    assert 0.4 * CAMERA_FPS <= fps <= 1.1 * CAMERA_FPS, f"{fps:.1f} fps"
    frame = inbox.latest
    assert frame.format == "jpeg" and bytes(frame.data[:2]) == b"\xff\xd8"
    assert frame.header.frame_id == KINECT_FRAME
    probe.node.destroy_subscription(subscription)
    assert sim.render_idle_within(5), "rendering stops when the last subscriber goes"


def test_the_kinect_cloud_parses_into_a_table_of_points(probe: Probe, joint_states: Inbox,
                                                        kinematics: UrdfKinematics) -> None:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    inbox = Inbox()
    # reliable, as the sim offers it: a best-effort cloud is lost whole to one dropped fragment under load
    subscription = probe.node.create_subscription(PointCloud2, "/head_mount_kinect/depth_registered/points", inbox,
                                                  QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE),
                                                  event_callbacks=quiet_events())  # destroyed while the probe spins
    cloud = wait_until(lambda: inbox.latest, 15, "the Kinect cloud")
    probe.node.destroy_subscription(subscription)
    assert cloud.header.frame_id == KINECT_FRAME
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("rgb", 12, 7)]
    records = np.frombuffer(bytes(cloud.data), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    assert len(records) == cloud.width > 100_000
    points = np.stack([records["x"], records["y"], records["z"]], axis=1).astype(float)
    camera_position, camera_orientation = kinematics.link_poses(positions(joint_states.latest))[KINECT_FRAME]
    in_footprint = Rotation.from_quat(camera_orientation).apply(points) + camera_position
    heights = in_footprint[:, 2]
    on_table = np.abs(heights - TABLE_TOP_Z) < 0.01
    assert on_table.mean() > 0.3, f"{on_table.mean():.0%} of the points lie on the table top"


def table_greenness(probe: Probe, joint_states: Inbox, kinematics: UrdfKinematics) -> dict[int, float]:
    """Per table section, the share of the Kinect cloud's table-top points coloured green (the highlight)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    inbox = Inbox()
    start = time.monotonic()
    # reliable, as the sim offers it: a best-effort cloud is lost whole to one dropped fragment under load
    subscription = probe.node.create_subscription(PointCloud2, "/head_mount_kinect/depth_registered/points", inbox,
                                                  QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE),
                                                  event_callbacks=quiet_events())  # destroyed while the probe spins
    try:
        # the second cloud after subscribing: rendered after the highlight command reached the physics
        wait_until(lambda: len(inbox.since(start)) >= 2, 20, "two Kinect clouds")
    finally:
        probe.node.destroy_subscription(subscription)
    points, colours = decode_point_cloud2(inbox.latest)
    camera_position, camera_orientation = kinematics.link_poses(positions(joint_states.latest))[KINECT_FRAME]
    in_footprint = Rotation.from_quat(camera_orientation).apply(points) + camera_position
    on_top = np.abs(in_footprint[:, 2] - TABLE_TOP_Z) < 0.005
    rgb = colours.astype(int)
    green = (rgb[:, 1] > rgb[:, 0] + 50) & (rgb[:, 1] > rgb[:, 2] + 40)
    shares = {}
    for section in table_sections():
        (x0, x1), (y0, y1) = section.x_range, section.y_range
        inside = on_top & (in_footprint[:, 0] > x0 + 0.02) & (in_footprint[:, 0] < x1 - 0.02) \
            & (in_footprint[:, 1] > y0 + 0.02) & (in_footprint[:, 1] < y1 - 0.02)
        if inside.sum() > 200:  # a section mostly hidden by objects or out of view says nothing
            shares[section.number] = float(green[inside].mean())
    return shares


def test_a_highlighted_section_from_dds_is_drawn_green_and_cleared(probe: Probe, joint_states: Inbox,
                                                                   kinematics: UrdfKinematics) -> None:
    """The bridge's recorder publishes std_msgs/Int32 (transient-local); the sim marks that section as in-process."""
    from rclpy.event_handler import PublisherEventCallbacks
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Int32

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    publisher = probe.node.create_publisher(Int32, "/crowdgrasp/highlighted_section", latched,
                                            event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
    try:
        publisher_matched(publisher)
        before = table_greenness(probe, joint_states, kinematics)
        assert before and max(before.values()) < 0.2, f"a section is green before any highlight: {before}"
        seen = sorted(before)
        wanted = seen[len(seen) // 2]
        publisher.publish(Int32(data=wanted))
        lit = table_greenness(probe, joint_states, kinematics)
        assert lit[wanted] > 0.8, f"section {wanted} is not green: {lit}"
        assert all(share < 0.2 for number, share in lit.items() if number != wanted), lit
        publisher.publish(Int32(data=0))  # placed: no section is marked
        cleared = table_greenness(probe, joint_states, kinematics)
        assert max(cleared.values()) < 0.2, f"the highlight stayed: {cleared}"
    finally:
        probe.node.destroy_publisher(publisher)


def test_reset_table_answers(probe: Probe) -> None:
    from std_srvs.srv import Trigger

    client = probe.node.create_client(Trigger, "/crowdgrasp/reset_table")
    assert client.wait_for_service(timeout_sec=10)
    response = client.call(Trigger.Request(), timeout_sec=10)
    assert response is not None and response.success
    assert "scattered" in response.message


def test_the_sim_killed_and_restarted_is_found_again_by_a_subscriber(
        sim: SimProcess, joint_states: Inbox, tmp_path: Path) -> None:
    sim.process.kill()
    sim.process.wait(10)
    time.sleep(0.5)
    gone = time.monotonic()
    time.sleep(0.5)
    assert not joint_states.since(gone), "no joint states from a dead sim"
    again = SimProcess(tmp_path / "again")
    try:
        wait_until(lambda: joint_states.since(gone), 20, "joint states from the restarted sim")
    finally:
        again.stop()


def test_sim_says_what_to_add_or_install() -> None:
    usage = subprocess.run([sys.executable, "-m", "crowdgrasp.cli", "sim"], capture_output=True, text=True, timeout=60)
    assert usage.returncode == 2 and "add --ros2" in usage.stderr
    no_rclpy = ("import sys; sys.modules['rclpy'] = None; from crowdgrasp.cli import main; "
                f"main(['sim', '--ros2', '--domain-id', '{DOMAIN_ID}'])")
    missing = subprocess.run([sys.executable, "-c", no_rclpy], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 1
    assert "ROS 2 support is not installed: pip install 'crowdgrasp[ros2]'" in missing.stderr


def test_a_sim_whose_physics_stops_stepping_stops_itself() -> None:
    import asyncio

    from robot_bridge.sim.physics import SimWorld
    from robot_bridge.sim_ros2.process import until_stopped_or_stalled

    world = SimWorld([], seed=1)  # the robot and table alone; its thread never started stands for a dead one
    try:
        with pytest.raises(RuntimeError, match="made no step in 2 s"):
            asyncio.run(until_stopped_or_stalled(world, asyncio.Event(), stall_s=1.5))
        world.start()

        async def stopped_later() -> None:
            stop = asyncio.Event()
            asyncio.get_running_loop().call_later(2.5, stop.set)
            await until_stopped_or_stalled(world, stop, stall_s=1.5)  # a stepping world is left alone

        asyncio.run(stopped_later())
    finally:
        world.stop()
