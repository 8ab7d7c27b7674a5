"""Grasp capture from DDS: ``Bridge(kind="ros2")`` in front of the real ``crowdgrasp sim --ros2`` process.

A roslibpy client picks a fruit up, the recorder (on ``Ros2GraspSource``: FK gripper pose, pressure
forces, the Kinect cloud taken after the capture moment) spools a record and the fake backend gets
it with its cloud; then the sim is killed while a capture waits for its cloud: the client is told,
no record is made of the half-finished grasp, and the bridge finds the restarted sim.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import roslibpy
from bridge_fake_backend import TOKEN, FakeBackend
from bridge_helpers import ROBOT_ID, SECRET, LoopThread, grant, recv_until, roslibpy_client

from robot_bridge.app import Bridge
from robot_bridge.config import BridgeConfig
from robot_bridge.pcd import read_pcd
from robot_bridge.sim.scene import TABLE_TOP_Z
from tests.ros2.conftest import DOMAIN_ID, Probe
from tests.ros2.pr2_harness import kill_sim, start_sim, stop_sim, top_down_goal, wait_until
from tests.ros2.sim_table import lay_the_table

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]

BASE_LINK_Z = 0.051
TABLE_Z = TABLE_TOP_Z - BASE_LINK_Z  # the table top in base_link
ROUND_FRUIT = ("plastic_orange", "plastic_apple", "plastic_lemon")
SEED = 11


class Platform:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.objects = lay_the_table(tmp / "sim", SEED)
        self.sim = start_sim(DOMAIN_ID, tmp / "sim", tmp / "sim.log", seed=SEED)
        self.backend = FakeBackend()
        self.loop = LoopThread()
        config = BridgeConfig(robot_id=ROBOT_ID, secret=SECRET, port=0, kind="ros2", domain_id=DOMAIN_ID,
                              backend_url=self.backend.url, robot_token=TOKEN, spool_dir=tmp / "spool",
                              upload_retry_initial_s=0.1, seed=3)
        self.bridge = Bridge(config)
        self.port = self.loop.run(self.bridge.start(), timeout=60)

    @property
    def pr2(self) -> Any:
        return self.bridge.ros2_robot

    def tool_position(self, side: str) -> np.ndarray | None:
        observation = (self.pr2.source.observe() or {}).get(side)
        return None if observation is None else observation.tool_position

    def close(self) -> None:
        try:
            self.loop.run(self.bridge.stop(), timeout=30)
        finally:
            self.loop.close()
            self.backend.close()
            stop_sim(self.sim)


@pytest.fixture(scope="module")
def platform(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Platform]:
    platform = Platform(tmp_path_factory.mktemp("grasp"))
    try:
        wait_until(lambda: platform.pr2.adapter.connected and platform.pr2.robot.kinematics is not None, 60,
                   "the sim's joint states and robot description over DDS")
        yield platform
    finally:
        platform.close()


@pytest.fixture()
def ros(platform: Platform) -> Iterator[roslibpy.Ros]:
    server = platform.bridge.server
    assert server is not None
    wait_until(lambda: server.controller is None, 10, "the previous controller to leave")
    client = roslibpy_client(platform.port, grant("control"), lambda: server.controller is not None)
    yield client
    client.close()


class Arm:
    """Moves one arm through the bridge as the teleop page does; arrival is read back by FK over DDS."""

    def __init__(self, platform: Platform, ros: roslibpy.Ros, side: str) -> None:
        self.platform, self.side = platform, side
        self.goal = roslibpy.Topic(ros, f"/{side}_arm_pose_goal", "geometry_msgs/PoseStamped")
        self.gripper = roslibpy.Topic(ros, f"/{side}_gripper_controller/command", "pr2_controllers_msgs/Pr2GripperCommand")
        time.sleep(0.3)  # the advertisements reach the bridge before the first publish

    def move(self, x: float, y: float, z: float, timeout: float = 15.0) -> None:
        self.goal.publish(roslibpy.Message(top_down_goal(x, y, z)))
        target = np.array([x, y, z])

        def arrived() -> bool:
            position = self.platform.tool_position(self.side)
            return position is not None and float(np.linalg.norm(position - target)) < 0.012

        wait_until(arrived, timeout, f"the {self.side} tool frame at {target}: at {self.platform.tool_position(self.side)}")

    def grip(self, gap: float) -> None:
        self.gripper.publish(roslibpy.Message({"position": gap, "max_effort": 50.0}))


def grasp_fruit(platform: Platform, ros: roslibpy.Ros, events: list[dict[str, Any]],
                choice: int = 0) -> tuple[Arm, tuple[float, float, float]]:
    """Open, hover above the ``choice``-th round fruit by ease of reach, lower, close: until the recorder says 'grasped'."""
    fruit = sorted((n for n in ROUND_FRUIT if n in platform.objects),
                   key=lambda n: abs(platform.objects[n][0] - 0.48) + abs(abs(platform.objects[n][1]) - 0.1))
    x, y, height = platform.objects[fruit[choice]]
    arm = Arm(platform, ros, "l" if y > 0 else "r")
    arm.grip(0.09)
    arm.move(x, y, TABLE_Z + height + 0.12)
    arm.move(x, y, TABLE_Z + max(0.015, height * 0.5))
    arm.grip(0.0)
    wait_until(lambda: any(e["type"] == "grasped" for e in events), 8, f"the recorder to see the grasp: {events}")
    return arm, (x, y, height)


def highlight_listener(make_rclpy_node: Callable[..., Probe]) -> list[int]:
    """What the bridge tells the robot on DDS of the highlighted section (std_msgs/Int32, transient-local)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Int32

    heard: list[int] = []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    make_rclpy_node().node.create_subscription(Int32, "/crowdgrasp/highlighted_section",
                                               lambda msg: heard.append(int(msg.data)), latched)
    return heard


def test_a_pickup_through_roslibpy_reaches_the_backend_with_its_cloud(platform: Platform, ros: roslibpy.Ros,
                                                                     make_rclpy_node: Callable[..., Probe]) -> None:
    events: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/crowdgrasp/grasp_events", "std_msgs/String").subscribe(lambda m: events.append(json.loads(m["data"])))
    time.sleep(0.3)
    arm, (x, y, height) = grasp_fruit(platform, ros, events)
    arm.move(x, y, TABLE_Z + height + 0.15)
    wait_until(lambda: any(e["type"] in ("captured", "capture_failed") for e in events), 25, f"a capture: {events}")
    captured = next(e for e in events if e["type"] in ("captured", "capture_failed"))
    assert captured["type"] == "captured" and captured["success"] is True, events
    assert captured["points"] > 200
    label = roslibpy.Service(ros, "/crowdgrasp/label_grasp", "crowdgrasp/LabelGrasp").call(
        roslibpy.ServiceRequest({"label": "round fruit"}), timeout=10)
    assert label["grasp_id"] == captured["grasp_id"] and 1 <= label["highlighted_section"] <= 6
    # the section goes to the robot on DDS (the sim draws it); a node joining after the label still hears it
    highlighted = highlight_listener(make_rclpy_node)
    wait_until(lambda: highlighted == [label["highlighted_section"]], 10, f"the highlight on DDS: {highlighted}")
    wait_until(lambda: platform.backend.by_key.get(captured["grasp_id"]) is not None, 15, "the record at the backend")
    record = platform.backend.records[platform.backend.by_key[captured["grasp_id"]]]
    metadata = record["metadata"]
    assert metadata["raw_label"] == "round fruit" and metadata["success"] is True
    assert metadata["sensor_frame"] == "head_mount_kinect_rgb_optical_frame"
    assert metadata["gripper_pose"]["frame"] == "base_link"
    assert np.allclose(metadata["gripper_pose"]["position"], [x, y, TABLE_Z + height + 0.15], atol=0.03)
    assert metadata["lift_height"] >= 0.05
    assert max(force for _t, force in metadata["finger_forces"]["left"]) > 0.5  # from the pressure topic
    points, _colours = read_pcd(record["cloud"])
    centre = points.mean(axis=0)
    # the cloud is the fruit in the gripper, in base_link: FK placed the camera right
    assert np.linalg.norm(centre[:2] - np.array([x, y])) < 0.05 and centre[2] > TABLE_Z + 0.08, centre
    arm.move(x, y, TABLE_Z + height * 0.5 + 0.02)  # put it back where it lay
    arm.grip(0.09)  # let go: the placement is detected from a second cloud, and the record is complete
    wait_until(lambda: any(e["type"] == "placed" for e in events), 20, f"the placement: {events}")
    wait_until(lambda: highlighted[-1:] == [0], 10, f"the highlight cleared on DDS once placed: {highlighted}")
    wait_until(lambda: platform.bridge.uploader is not None and platform.bridge.uploader.pending() == [], 15,
               "the placement update posted")


def test_the_sim_killed_during_a_capture_leaves_no_record(platform: Platform, ros: roslibpy.Ros) -> None:
    from websockets.sync.client import connect

    events: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/crowdgrasp/grasp_events", "std_msgs/String").subscribe(lambda m: events.append(json.loads(m["data"])))
    time.sleep(0.3)
    before = set(platform.backend.by_key)
    recorder = platform.bridge.recorder
    assert recorder is not None
    with connect(f"ws://127.0.0.1:{platform.port}", open_timeout=5) as watcher:
        watcher.send(json.dumps(grant("watch")))
        arm, (x, y, height) = grasp_fruit(platform, ros, events, choice=1)
        arm.goal.publish(roslibpy.Message(top_down_goal(x, y, TABLE_Z + height + 0.15)))
        wait_until(lambda: recorder.arms[arm.side].phase == "capturing", 20, f"the capture to start: {events}")
        kill_sim(platform.sim)  # the Kinect cloud is being rendered: it never arrives
        lost = recv_until(watcher, lambda m: m.get("op") == "status", timeout=10)
        assert "not on the ROS 2 graph" in lost["msg"]
        wait_until(lambda: any(e["type"] == "capture_failed" for e in events), 20, f"the capture to give up: {events}")
        assert not any(e["type"] == "captured" for e in events), events
        platform.sim = start_sim(DOMAIN_ID, platform.tmp / "sim", platform.tmp / "sim.log", seed=SEED)
        wait_until(lambda: platform.pr2.adapter.connected, 60, "the bridge to find the restarted sim")
        wait_until(lambda: recorder.arms[arm.side].phase == "idle", 10, "the recorder to see the open gripper")
    assert set(platform.backend.by_key) == before  # nothing posted of the grasp the crash cut short
    assert platform.bridge.uploader is not None and platform.bridge.uploader.pending() == []
