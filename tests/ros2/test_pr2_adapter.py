"""The PR2 adapter against the real ``crowdgrasp sim --ros2`` process over DDS, driven by rosbridge clients.

The bridge is ``Bridge(kind="ros2")``, what ``bridge --ros2`` runs, with the PR2 profile attached; what is
checked is what a browser sees: tf in its format, an arm moved and a gripper closed through roslibpy,
a malformed goal refused, and the sim killed and restarted mid-session.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import roslibpy
from bridge_helpers import ROBOT_ID, SECRET, LoopThread, grant, recv_until, roslibpy_client
from websockets.sync.client import connect

from robot_bridge.app import Bridge
from robot_bridge.config import BridgeConfig
from robot_bridge.ros2.pr2 import Pr2OnRos2
from tests.ros2.conftest import DOMAIN_ID
from tests.ros2.pr2_harness import kill_sim, start_sim, stop_sim, top_down_goal, wait_until

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]


class Harness:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.sim = start_sim(DOMAIN_ID, tmp / "sim", tmp / "sim.log")
        self.loop = LoopThread()
        config = BridgeConfig(robot_id=ROBOT_ID, secret=SECRET, port=0, kind="ros2", domain_id=DOMAIN_ID,
                              spool_dir=tmp / "spool")
        self.bridge = Bridge(config)
        self.port = self.loop.run(self.bridge.start(), timeout=60)
        assert self.bridge.server is not None
        self.server = self.bridge.server
        self.pr2: Pr2OnRos2 = self.bridge.ros2_robot
        self.url = f"ws://127.0.0.1:{self.port}"

    def tool_position(self, side: str) -> np.ndarray | None:
        observation = (self.pr2.source.observe() or {}).get(side)
        return None if observation is None else observation.tool_position

    def gap(self, side: str) -> float:
        """The finger gap the grasp source observes (NaN before any joint state)."""
        observation = (self.pr2.source.observe() or {}).get(side)
        return float("nan") if observation is None else observation.gap

    def close(self) -> None:
        try:
            self.loop.run(self.bridge.stop(), timeout=30)
        finally:
            self.loop.close()
            stop_sim(self.sim)


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Harness]:
    h = Harness(tmp_path_factory.mktemp("pr2"))
    try:
        wait_until(lambda: h.pr2.adapter.connected and h.pr2.robot.kinematics is not None, 60,
                   "the sim's joint states and robot description over DDS")
        yield h
    finally:
        h.close()


@pytest.fixture()
def ros(harness: Harness) -> Iterator[roslibpy.Ros]:
    wait_until(lambda: harness.server.controller is None, 10, "the previous controller to leave")
    client = roslibpy_client(harness.port, grant("control"), lambda: harness.server.controller is not None)
    yield client
    client.close()


# a rate measured on two shared cores: under the full suite a slow second has given 6.8 Hz; a real
# fault (the executor stopped, the robot lost) fails every try, and the message says which
@pytest.mark.flaky(reruns=2)
def test_tf_and_tf_static_in_the_browsers_format(harness: Harness, ros: roslibpy.Ros) -> None:
    static: list[dict[str, Any]] = []
    moving: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/tf_static", "tf2_msgs/TFMessage").subscribe(static.append)
    roslibpy.Topic(ros, "/tf", "tf2_msgs/TFMessage").subscribe(moving.append)
    wait_until(lambda: static and len(moving) >= 5, 10, "/tf_static (latched) and /tf at 20 Hz")
    started = time.monotonic()
    count = len(moving)
    time.sleep(1.0)
    rate = (len(moving) - count) / (time.monotonic() - started)
    assert 12 <= rate <= 25, (f"/tf at {rate:.1f} Hz, expected about 20 (robot connected: {harness.pr2.adapter.connected}, "
                              f"last joint state {harness.pr2.robot.age():.1f} s ago, executor spinning: "
                              f"{harness.pr2.adapter.runtime.spinning})")
    fixed = {t["child_frame_id"]: t for t in static[0]["transforms"]}
    base = fixed["base_link"]
    assert base["header"]["frame_id"] == "base_footprint"
    assert base["transform"]["translation"]["z"] == pytest.approx(0.051)
    assert set(base["header"]["stamp"]) == {"secs", "nsecs"}  # rosbridge's ROS 1 JSON, as the page reads it
    assert "head_mount_kinect_rgb_optical_frame" in fixed and "l_gripper_tool_frame" in fixed
    frames = {t["child_frame_id"]: t for t in moving[-1]["transforms"]}
    assert {"torso_lift_link", "head_pan_link", "l_shoulder_pan_link", "r_wrist_roll_link"} <= set(frames)
    rotation = frames["l_shoulder_pan_link"]["transform"]["rotation"]
    assert sum(rotation[k] ** 2 for k in "xyzw") == pytest.approx(1.0)
    urdf = roslibpy.Service(ros, "/crowdgrasp/robot_description", "crowdgrasp/GetRobotDescription").call(
        roslibpy.ServiceRequest({}), timeout=10)["urdf"]
    assert urdf == harness.pr2.robot.urdf and "<robot" in urdf


def test_an_arm_moves_and_a_gripper_closes_through_roslibpy(harness: Harness, ros: roslibpy.Ros) -> None:
    statuses: list[str] = []
    states: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/crowdgrasp/goal_status", "std_msgs/String").subscribe(lambda m: statuses.append(m["data"]))
    roslibpy.Topic(ros, "/l_gripper_controller/state", "pr2_controllers_msgs/JointControllerState").subscribe(states.append)
    goal = roslibpy.Topic(ros, "/l_arm_pose_goal", "geometry_msgs/PoseStamped")
    gripper = roslibpy.Topic(ros, "/l_gripper_controller/command", "pr2_controllers_msgs/Pr2GripperCommand")
    target = np.array([0.55, 0.25, 0.75])
    time.sleep(0.5)  # the advertisements reach the bridge before the first publish
    goal.publish(roslibpy.Message(top_down_goal(*target)))
    wait_until(lambda: any(json.loads(s).get("state") == "accepted" for s in statuses), 10, f"goal accepted: {statuses}")

    def near_target() -> bool:
        position = harness.tool_position("l")
        return position is not None and float(np.linalg.norm(position - target)) < 0.015

    wait_until(near_target, 20, f"the left tool frame (by FK) at {target}: at {harness.tool_position('l')}")
    gripper.publish(roslibpy.Message({"position": 0.0, "max_effort": 50.0}))
    wait_until(lambda: states and states[-1]["set_point"] == 0.0 and states[-1]["process_value"] < 0.005, 10,
               f"the gripper closed: {states[-1:]}")
    observation = (harness.pr2.source.observe() or {})["l"]
    assert observation.gap < 0.005 and observation.gap_target == 0.0 and observation.forces is not None
    pressure: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/pressure/l_gripper_motor", "pr2_msgs/PressureState").subscribe(pressure.append)
    wait_until(lambda: pressure, 5, "pressure from the DDS Int16MultiArray")
    assert len(pressure[-1]["l_finger_tip"]) == 22 and len(pressure[-1]["r_finger_tip"]) == 22
    gripper.publish(roslibpy.Message({"position": 0.09, "max_effort": 50.0}))


def test_a_bad_pose_goal_is_refused_with_the_publish_id(harness: Harness) -> None:
    wait_until(lambda: harness.server.controller is None, 10, "the previous controller to leave")
    with connect(harness.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("control")))
        ws.send(json.dumps({"op": "advertise", "topic": "/r_arm_pose_goal", "type": "geometry_msgs/PoseStamped"}))
        bad = top_down_goal(0.5, -0.2, 0.7)
        bad["pose"]["orientation"] = {"x": 0, "y": 0, "z": 0, "w": 0}
        ws.send(json.dumps({"op": "publish", "id": "goal-1", "topic": "/r_arm_pose_goal", "msg": bad}))
        status = recv_until(ws, lambda m: m.get("op") == "status" and m.get("id") == "goal-1")
        assert status["level"] == "error" and "quaternion" in status["msg"]


def test_the_sim_killed_mid_session_then_back(harness: Harness) -> None:
    wait_until(lambda: harness.server.controller is None, 10, "the previous controller to leave")
    with connect(harness.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("control")))
        ws.send(json.dumps({"op": "subscribe", "topic": "/crowdgrasp/goal_status", "type": "std_msgs/String"}))
        ws.send(json.dumps({"op": "advertise", "topic": "/l_gripper_controller/command",
                            "type": "pr2_controllers_msgs/Pr2GripperCommand"}))
        time.sleep(0.3)
        old_description = harness.pr2.robot.urdf
        kill_sim(harness.sim)
        lost = recv_until(ws, lambda m: m.get("op") == "status", timeout=10)
        assert lost["level"] == "error" and "not on the ROS 2 graph" in lost["msg"]
        said = recv_until(ws, lambda m: m.get("op") == "publish" and m["topic"] == "/crowdgrasp/goal_status", timeout=5)
        assert json.loads(said["msg"]["data"])["state"] == "robot_lost"
        ws.send(json.dumps({"op": "publish", "id": "grip-1", "topic": "/l_gripper_controller/command",
                            "msg": {"position": 0.0, "max_effort": 20.0}}))
        refused = recv_until(ws, lambda m: m.get("op") == "status" and m.get("id") == "grip-1", timeout=5)
        assert "was not sent" in refused["msg"]
        with connect(harness.url, open_timeout=5) as newcomer:  # a page opened while the robot is away
            newcomer.send(json.dumps(grant("watch")))
            newcomer.send(json.dumps({"op": "subscribe", "topic": "/crowdgrasp/goal_status", "type": "std_msgs/String"}))
            told = recv_until(newcomer, lambda m: m.get("op") == "publish" and m["topic"] == "/crowdgrasp/goal_status",
                              timeout=5)
            assert json.loads(told["msg"]["data"])["state"] == "robot_lost"

        harness.pr2.robot.urdf = None  # so that the restarted robot's description is seen to arrive again
        harness.sim = start_sim(DOMAIN_ID, harness.tmp / "sim", harness.tmp / "sim.log")
        back = recv_until(ws, lambda m: m.get("op") == "publish" and m["topic"] == "/crowdgrasp/goal_status"
                          and json.loads(m["msg"]["data"]).get("state") == "robot_back", timeout=60)
        assert back
        wait_until(lambda: harness.pr2.robot.urdf == old_description, 10, "the description re-read from the restarted sim")
        ws.send(json.dumps({"op": "publish", "id": "grip-2", "topic": "/l_gripper_controller/command",
                            "msg": {"position": 0.05, "max_effort": 20.0}}))
        wait_until(lambda: abs(harness.gap("l") - 0.05) < 0.004, 10, "the restarted sim's gripper follows a command again")
