"""The simulated PR2 end to end, driven by roslibpy: cameras, arm goals, a grasp, its label and placement."""

from __future__ import annotations

import base64
import io
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
import pytest
import roslibpy
from bridge_fake_backend import TOKEN, FakeBackend
from bridge_helpers import BASE_LINK_Z, ROBOT_ID, SECRET, Driver, LoopThread, grant, recv_until, roslibpy_client, wait_for
from PIL import Image
from websockets.sync.client import connect

from robot_bridge.app import Bridge
from robot_bridge.config import BridgeConfig
from robot_bridge.pcd import read_pcd
from robot_bridge.sim.scene import TABLE_TOP_Z, table_sections

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]


class SimFixture:
    def __init__(self, loop: LoopThread, bridge: Bridge, backend: FakeBackend) -> None:
        self.loop, self.bridge, self.backend = loop, bridge, backend
        self.url = f"ws://127.0.0.1:{bridge.port}"
        self.world = bridge.world

    def link_position(self, name: str) -> np.ndarray:
        return np.asarray(self.world.latest.link_poses[self.world.scene.links[name]][0])


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimFixture]:
    backend = FakeBackend()
    loop = LoopThread()
    config = BridgeConfig(robot_id=ROBOT_ID, secret=SECRET, port=0, backend_url=backend.url, robot_token=TOKEN,
                          spool_dir=tmp_path_factory.mktemp("spool"), seed=3, upload_retry_initial_s=0.1)
    bridge = Bridge(config)
    loop.run(bridge.start(), timeout=90)
    yield SimFixture(loop, bridge, backend)
    loop.run(bridge.stop(), timeout=30)
    loop.close()
    backend.close()


@pytest.fixture()
def ros(sim: SimFixture) -> Iterator[roslibpy.Ros]:
    # an earlier test's controller may still be closing: a second controller would be refused
    assert wait_for(lambda: sim.bridge.server is not None and sim.bridge.server.controller is None, timeout=10)
    client = roslibpy_client(sim.bridge.port, grant("control"), lambda: sim.bridge.server.controller is not None)
    yield client
    client.close()
    wait_for(lambda: sim.bridge.server is not None and sim.bridge.server.controller is None)


def test_lists_topics_and_streams_camera_frames_only_while_watched(sim: SimFixture, ros: roslibpy.Ros) -> None:
    topics = ros.get_topics()
    for topic in ("/joint_states", "/tf", "/head_mount_kinect/rgb/image_raw/compressed", "/l_forearm_cam/image_raw/compressed",
                  "/l_arm_pose_goal", "/r_gripper_controller/command", "/head_traj_controller/command", "/crowdgrasp/grasp_events"):
        assert topic in topics
    assert "/crowdgrasp/label_grasp" in ros.get_services()
    frames: list[dict[str, Any]] = []
    camera = roslibpy.Topic(ros, "/head_mount_kinect/rgb/image_raw/compressed", "sensor_msgs/CompressedImage")
    camera.subscribe(frames.append)
    assert wait_for(lambda: len(frames) >= 3, timeout=10)
    image = Image.open(io.BytesIO(base64.b64decode(frames[-1]["data"])))
    assert image.format == "JPEG" and image.size == (320, 240) and frames[-1]["format"] == "jpeg"
    camera.unsubscribe()
    assert wait_for(lambda: "head" not in sim.bridge.robot._streams, timeout=5)
    count = len(frames)
    time.sleep(0.5)
    assert len(frames) <= count + 1


def test_nan_and_unreachable_goals_get_status_errors(sim: SimFixture) -> None:
    with connect(sim.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("control")))
        ws.send(json.dumps({"op": "advertise", "topic": "/l_arm_pose_goal", "type": "geometry_msgs/PoseStamped"}))
        bad = [
            ({"header": {"frame_id": "base_link"}, "pose": {"position": {"x": float("nan"), "y": 0, "z": 1},
                                                            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}, "NaN"),
            ({"header": {"frame_id": "base_link"}, "pose": {"position": {"x": 3.0, "y": 0, "z": 1},
                                                            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}, "unreachable"),
            ({"header": {"frame_id": "moon"}, "pose": {"position": {"x": 0.5, "y": 0, "z": 1},
                                                       "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}, "unknown frame"),
            ({"pose": {"position": {"x": 0.5}}}, "PoseStamped"),
        ]
        for n, (msg, text) in enumerate(bad):
            # json.dumps writes NaN, which is not JSON: that case must still be answered, not crash the server
            ws.send(json.dumps({"op": "publish", "id": f"bad{n}", "topic": "/l_arm_pose_goal", "msg": msg}))
            status = recv_until(ws, lambda m, n=n: m.get("op") == "status" and m.get("id") == f"bad{n}", timeout=10)
            assert text in status["msg"], status
        ws.send(json.dumps({"op": "subscribe", "id": "js", "topic": "/joint_states"}))
        state = recv_until(ws, lambda m: m.get("topic") == "/joint_states", timeout=5)
        assert "l_shoulder_pan_joint" in state["msg"]["name"] and "l_gripper_joint" in state["msg"]["name"]


def test_grasp_lift_label_and_place(sim: SimFixture, ros: roslibpy.Ros) -> None:
    world = sim.world
    names = world.spec.object_names
    compact = [i for i, n in enumerate(names) if n in ("plastic_orange", "plastic_apple", "plastic_lemon", "plastic_peach")]
    index = min(compact, key=lambda i: abs(world.latest.object_poses[i][0][0] - 0.48) + abs(abs(world.latest.object_poses[i][0][1]) - 0.1))
    low, high = p.getAABB(world.scene.objects[index], physicsClientId=world.client)
    x, y = (low[0] + high[0]) / 2, (low[1] + high[1]) / 2
    height = high[2] - TABLE_TOP_Z
    side = "l" if y > 0 else "r"
    events: list[dict[str, Any]] = []
    roslibpy.Topic(ros, "/crowdgrasp/grasp_events", "std_msgs/String").subscribe(lambda m: events.append(json.loads(m["data"])))
    driver = Driver(sim.world, ros, side)
    table_z = TABLE_TOP_Z - BASE_LINK_Z
    driver.grip(0.09)
    driver.move(x, y, table_z + height + 0.12)
    driver.move(x, y, table_z + max(0.015, height * 0.5))
    driver.grip(0.0, max_effort=20.0)
    assert wait_for(lambda: any(e["type"] == "grasped" for e in events), timeout=5)
    driver.move(x, y, table_z + height + 0.15)
    assert wait_for(lambda: any(e["type"] == "captured" for e in events), timeout=10), events
    captured = next(e for e in events if e["type"] == "captured")
    assert captured["success"] and captured["points"] > 100

    label = roslibpy.Service(ros, "/crowdgrasp/label_grasp", "crowdgrasp/LabelGrasp")
    answer = label.call(roslibpy.ServiceRequest({"label": "orange ball"}), timeout=5)
    section = answer["highlighted_section"]
    assert 1 <= section <= 6 and answer["grasp_id"] == captured["grasp_id"]
    assert wait_for(lambda: len(sim.backend.records) == 1, timeout=10)
    record = next(iter(sim.backend.records.values()))
    assert record["key"] == captured["grasp_id"] and record["metadata"]["raw_label"] == "orange ball"
    assert record["metadata"]["gripper_pose"]["frame"] == "base_link" and record["metadata"]["arm"] in ("left", "right")
    assert len(record["metadata"]["finger_forces"]["left"]) > 10
    squeeze = [f for _, f in record["metadata"]["finger_forces"]["left"] + record["metadata"]["finger_forces"]["right"]]
    # the effort limit (20 N, not the default 50) governs the sustained squeeze; the fingers meeting the
    # object can read a short impact above it, as real pads do
    in_contact = [f for f in squeeze if f > 1.0]
    assert 10.0 < float(np.median(in_contact)) <= 30.0, squeeze
    points, colours = read_pcd(record["cloud"])
    held = np.asarray(world.latest.object_poses[index][0]) - [0, 0, BASE_LINK_Z]
    assert len(points) > 100 and np.linalg.norm(points.mean(axis=0) - held) < 0.05  # the object, in base_link

    # put it down inside the highlighted section, at the point of it nearest this arm's shoulder
    target = table_sections()[section - 1]
    shoulder_y = 0.188 if side == "l" else -0.188
    # well inside it: a round object rolls a little when let go
    px = float(np.clip(0.45, target.x_range[0] + 0.1, target.x_range[1] - 0.1))
    py = float(np.clip(shoulder_y, target.y_range[0] + 0.1, target.y_range[1] - 0.1))
    driver.move(px, py, table_z + height + 0.15, timeout=15)
    driver.move(px, py, table_z + height * 0.5 + 0.01)
    driver.grip(0.09)
    time.sleep(0.8)
    driver.move(px, py, table_z + height + 0.2)
    assert wait_for(lambda: any(e["type"] == "placed" for e in events), timeout=15), events
    placed = next(e for e in events if e["type"] == "placed")
    assert placed["section"] == section and placed["hit"] is True
    assert wait_for(lambda: record["metadata"]["placement_hit"] is True, timeout=10)
    assert record["metadata"]["placement_section"] == section
    assert wait_for(lambda: sim.bridge.uploader is not None and sim.bridge.uploader.pending() == [], timeout=10)


def test_arm_moves_smoothly_within_limits_and_holds_when_control_is_lost(sim: SimFixture) -> None:
    from robot_bridge.sim.kinematics import ARM_JOINT_NAMES
    from robot_bridge.sim.physics import ARM_VELOCITY
    from robot_bridge.sim.pr2_urdf import arm_limits

    world = sim.world
    joints = world.arm_joints["l"]
    samples: list[tuple[float, np.ndarray]] = []
    with connect(sim.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("control")))
        ws.send(json.dumps({"op": "advertise", "topic": "/l_arm_pose_goal", "type": "geometry_msgs/PoseStamped"}))
        goal = {"header": {"frame_id": "base_link"},
                "pose": {"position": {"x": 0.5, "y": 0.45, "z": 0.85}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}
        ws.send(json.dumps({"op": "publish", "id": "g", "topic": "/l_arm_pose_goal", "msg": goal}))
        deadline = time.monotonic() + 10
        assert wait_for(lambda: world.arms["l"].goal is not None, timeout=5)
        while time.monotonic() < deadline and world.arms["l"].goal is not None:
            snapshot = world.latest
            samples.append((snapshot.sim_time, np.array([snapshot.joint_positions[j] for j in joints])))
            time.sleep(0.02)
        assert world.arms["l"].goal is None, "move did not finish"
        ws.send(json.dumps({"op": "publish", "id": "g2", "topic": "/l_arm_pose_goal",
                            "msg": {**goal, "pose": {**goal["pose"], "position": {"x": 0.45, "y": 0.2, "z": 0.7}}}}))
        assert wait_for(lambda: world.arms["l"].goal is not None, timeout=5)
    # the controller is gone: the arm stops where it is
    assert wait_for(lambda: world.arms["l"].goal is None, timeout=5)
    for (t0, q0), (t1, q1) in zip(samples, samples[1:]):
        if t1 - t0 > 1e-3:
            velocity = np.abs(q1 - q0) / (t1 - t0)
            limits = np.array([ARM_VELOCITY[n] for n in ARM_JOINT_NAMES])
            assert np.all(velocity <= limits * 1.3 + 0.05), (velocity, limits)
    for _, q in samples:
        for value, name in zip(q, ARM_JOINT_NAMES):
            bounds = arm_limits("l", name)
            if bounds is not None:
                assert bounds[0] - 0.02 <= value <= bounds[1] + 0.02, (name, value)


def test_head_pan_and_tilt(sim: SimFixture, ros: roslibpy.Ros) -> None:
    world = sim.world
    pan_joint, tilt_joint = world.head_joints
    head = roslibpy.Topic(ros, "/head_traj_controller/command", "trajectory_msgs/JointTrajectory")
    head.publish(roslibpy.Message({"joint_names": ["head_pan_joint", "head_tilt_joint"], "points": [{"positions": [0.4, 0.8]}]}))
    assert wait_for(lambda: abs(world.latest.joint_positions[pan_joint] - 0.4) < 0.02
                    and abs(world.latest.joint_positions[tilt_joint] - 0.8) < 0.02, timeout=5)
    head.publish(roslibpy.Message({"joint_names": ["head_pan_joint", "head_tilt_joint"], "points": [{"positions": [0.0, 1.0]}]}))
    assert wait_for(lambda: abs(world.latest.joint_positions[pan_joint]) < 0.02, timeout=5)


def test_the_next_run_starts_where_the_last_left_the_objects(tmp_path: Path) -> None:
    from robot_bridge.config import DEFAULT_OBJECTS, default_objects_dir
    from robot_bridge.sim.physics import SimWorld

    dirs = [default_objects_dir() / n for n in DEFAULT_OBJECTS[:3]]
    first = SimWorld(dirs, seed=11, state_path=tmp_path / "table-state.json", realtime=False)
    first.stop()
    saved = first.latest.object_poses
    second = SimWorld(dirs, seed=99, state_path=tmp_path / "table-state.json", realtime=False)
    try:
        for before, after in zip(saved, second.latest.object_poses):
            assert np.linalg.norm(np.subtract(before[0], after[0])) < 0.01
    finally:
        second.stop()
    third = SimWorld(dirs, seed=99, state_path=None, realtime=False)
    try:
        assert any(np.linalg.norm(np.subtract(a[0], b[0])) > 0.02 for a, b in zip(saved, third.latest.object_poses))
    finally:
        third.stop()


def test_a_flood_of_pose_goals_is_coalesced_and_the_robot_stays_responsive(sim: SimFixture) -> None:
    world = sim.world
    with connect(sim.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("control")))
        ws.send(json.dumps({"op": "advertise", "topic": "/r_arm_pose_goal", "type": "geometry_msgs/PoseStamped"}))
        q = {"x": 0.0, "y": 0.7071068, "z": 0.0, "w": 0.7071068}
        for n in range(300):  # a marker dragged far faster than any UI sends
            y = -0.35 + 0.2 * n / 299
            ws.send(json.dumps({"op": "publish", "topic": "/r_arm_pose_goal", "msg": {
                "header": {"frame_id": "base_link"}, "pose": {"position": {"x": 0.5, "y": y, "z": 0.72}, "orientation": q}}}))
        started = time.monotonic()
        ws.send(json.dumps({"op": "call_service", "id": "ping", "service": "/rosapi/topics"}))
        recv_until(ws, lambda m: m.get("id") == "ping", timeout=10)
        assert time.monotonic() - started < 2.0
        final = np.array([0.5, -0.15, 0.72 + BASE_LINK_Z])
        tool = lambda: np.asarray(world.latest.link_poses[world.scene.links["r_gripper_tool_frame"]][0])  # noqa: E731
        assert wait_for(lambda: np.linalg.norm(tool() - final) < 0.015 and world.arms["r"].goal is None, timeout=15), tool()
