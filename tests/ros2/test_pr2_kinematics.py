"""Forward kinematics from the URDF string against pybullet's own link poses of the sim's PR2."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from robot_bridge.ros2.kinematics import UrdfError, UrdfKinematics
from robot_bridge.sim.pr2_urdf import pr2_urdf


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return float((Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude())


def test_every_link_pose_matches_pybullet_for_random_joint_positions(tmp_path: Path) -> None:
    urdf = pr2_urdf()
    path = tmp_path / "pr2.urdf"
    path.write_text(urdf)
    kinematics = UrdfKinematics(urdf)
    assert kinematics.root == "base_footprint"
    client = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(path), useFixedBase=True, physicsClientId=client)
        rng = np.random.default_rng(7)
        checked = 0
        for _ in range(5):
            positions: dict[str, float] = {}
            link_index: dict[str, int] = {}
            for index in range(p.getNumJoints(robot, physicsClientId=client)):
                info = p.getJointInfo(robot, index, physicsClientId=client)
                link_index[info[12].decode()] = index
                if info[2] == p.JOINT_FIXED:
                    continue
                low, high = (info[8], info[9]) if info[8] < info[9] else (-np.pi, np.pi)
                value = float(rng.uniform(low, high))
                positions[info[1].decode()] = value
                p.resetJointState(robot, index, value, physicsClientId=client)
            poses = kinematics.link_poses(positions)
            for link, index in link_index.items():
                state = p.getLinkState(robot, index, computeForwardKinematics=True, physicsClientId=client)
                position, orientation = poses[link]
                assert np.allclose(position, state[4], atol=1e-5), link
                assert _angle_between(orientation, np.asarray(state[5])) < 1e-5, link
                checked += 1
        assert checked == 5 * len(link_index)
    finally:
        p.disconnect(client)


def test_poses_in_another_frame_and_the_tf_split() -> None:
    kinematics = UrdfKinematics(pr2_urdf())
    positions = {"torso_lift_joint": 0.2}
    in_base_link = kinematics.link_poses(positions, frame="base_link")
    in_root = kinematics.link_poses(positions)
    assert np.allclose(in_base_link["torso_lift_link"][0], in_root["torso_lift_link"][0] - [0, 0, 0.051])
    moving = {child for _parent, child, _pose in kinematics.joint_poses(positions, moving=True)}
    fixed = {child for _parent, child, _pose in kinematics.joint_poses(positions, moving=False)}
    assert "torso_lift_link" in moving and "l_gripper_tool_frame" in fixed and "base_link" in fixed
    assert moving | fixed == set(kinematics.links) - {"base_footprint"}
    assert "torso_lift_joint" in kinematics.moving_joints


def test_mimic_joints_follow_their_source() -> None:
    urdf = """<robot name="r"><link name="a"/><link name="b"/><link name="c"/>
      <joint name="j1" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="0 1 0"/></joint>
      <joint name="j2" type="prismatic"><parent link="a"/><child link="c"/><axis xyz="0 1 0"/>
        <mimic joint="j1" multiplier="-1" offset="0.01"/></joint></robot>"""
    poses = UrdfKinematics(urdf).link_poses({"j1": 0.03})
    assert np.allclose(poses["b"][0], [0, 0.03, 0]) and np.allclose(poses["c"][0], [0, -0.02, 0])


@pytest.mark.parametrize("urdf, message", [
    ("<robot", "not valid XML"),
    ("<model/>", "not <robot>"),
    ('<robot name="r"><link name="a"/><link name="b"/></robot>', "exactly one root link"),
    ('<robot name="r"><link name="a"/><link name="b"/><joint name="j" type="revolute"><parent link="a"/>'
     '<child link="b"/><origin xyz="0 nan 0"/></joint></robot>', "finite numbers"),
])
def test_bad_descriptions_say_what_is_wrong(urdf: str, message: str) -> None:
    with pytest.raises(UrdfError, match=message):
        UrdfKinematics(urdf)
