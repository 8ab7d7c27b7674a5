"""The sim rig: one object on the simulated PR2's table, driven through the robot's own command path.

The robot's own part of grasp-eval: placing the object, the head Kinect capture, the arm's IK
reachability and a grasp's execution (open, approach from the pre-grasp, close, lift 15 cm, hold 2 s).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from robot_bridge.config import BridgeConfig
from robot_bridge.recorder import Capture, GraspRecorder
from robot_bridge.sim.objects import read_convex_parts
from robot_bridge.sim.physics import TUCKED, ArmMotion, SimWorld
from robot_bridge.sim.pr2_urdf import GRIPPER_MAX_GAP, PAD_X, TOOL_X
from robot_bridge.sim.render import Renderer
from robot_bridge.sim.robot import SimBody
from robot_bridge.sim.scene import TABLE_TOP_Z
from worker.perception.grasp_planning import MAX_UPRIGHT_TILT, approach_tilt

BASE_LINK_Z = 0.051  # base_link above base_footprint (the sim's world frame)
TABLE_Z_IN_BASE = TABLE_TOP_Z - BASE_LINK_Z
LIFT_SUCCESS_M = 0.10  # the success: lifted 10 cm ...
HOLD_S = 2.0  # ... and still held 2 s later
LIFT_TO_M = 0.15  # how far the gripper rises after closing (clear of the 10 cm bar)
PREGRASP_BACKOFF_M = 0.10  # approach from this far back along the tool's x axis (its approach axis)
FINGER_CLEARANCE_M = 0.012  # a tool frame this close above the table puts the finger tips into it
# what the teleop page sends with every gripper command; the robot closes with it too: at the gripper's
# full 100 N a lying marker (2 cm round) squirts out from between the fingers (0 of 4 against 3 of 4)
GRIP_EFFORT = 50.0
HOVER_M = 0.30  # first waypoint: this high above the table, over the pre-grasp
#: The arm did not get to the pre-grasp (the IK reached it, the joint-space path did not): the fingers
#: never touched the object, so the next reachable grasp is tried (at most MAX_APPROACHES in all) and
#: nothing is fed back, since the grasp itself was never tried.
APPROACH_FAILED = "pre-grasp not reached"
MAX_APPROACHES = 3
# The finger pads (robot_bridge/sim/pr2_urdf.py): 5 cm long boxes centred 8 mm behind PAD_X, so they
# reach only 5 mm past the tool frame and run 4.5 cm back from there towards the palm.
PAD_LENGTH_M = 0.05
PAD_TIP_PAST_TOOL_M = PAD_X - 0.008 + PAD_LENGTH_M / 2 - TOOL_X
PAD_HALF_WIDTH_M = 0.012  # the finger pads' half width across the closing direction (tool z)
PALM_BEHIND_TOOL_M = TOOL_X - 0.11  # the palm's front face (its 10 cm box starts 1 cm ahead of the wrist)
PALM_CLEARANCE_M = 0.01  # the palm stays this far above a tall object's top
PAD_COVER_M = 0.015  # the pads' tips go this far below the object's widest section (the arm's IK allows 5 mm)
MIN_PAD_OVERLAP_M = 0.035  # and the tool frame at least this far below the object's top
REACHED_TOLERANCE_M = 0.02  # a tool frame further than this from its goal did not get there
STRAIGHT_STEP_M = 0.025  # the approach and the lift go in straight steps this long
ARM_TIMEOUT_S = 8.0  # simulated seconds a pose goal may take before the arm counts as stuck


def top_down(yaw: float) -> np.ndarray:
    """The tool frame's orientation pointing straight down (x axis to -z), fingers across ``yaw`` + 90°."""
    return np.asarray(p.getQuaternionFromEuler([0.0, math.pi / 2, yaw]))


def pose_from(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    pose[:3, 3] = position
    return pose


@dataclass(frozen=True)
class Placement:
    """Where a trial lays its object: a rest pose (index into ``SimRig.rest_orientations``), yaw, x, y."""

    rest: int
    yaw: float
    x: float
    y: float


@dataclass
class Outcome:
    success: bool
    reason: str
    lifted_m: float = 0.0
    #: where the fingers were on the object as they began to close (``grasp_against_truth``)
    truth: dict[str, float] = field(default_factory=dict)


class SimRig:
    """One object on the simulated PR2's table, driven through the robot's own command path.

    Pose goals go through ``SimBody.goal_in_world`` and ``solve_and_move`` (what a browser's
    PoseStamped on ``/{side}_arm_pose_goal`` runs), the gripper through ``SimWorld.set_gripper`` (what a
    Pr2GripperCommand runs). The physics thread steps without real time; waits are in simulated time.
    """

    def __init__(self, object_dir: Path, seed: int) -> None:
        self.name = object_dir.name
        self.config = BridgeConfig(robot_id="grasp-eval", secret="unused-in-process", realtime=False)
        self.world = SimWorld([object_dir], seed=seed, realtime=False)
        self.renderer = Renderer(self.world.spec)
        self.statuses: list[dict[str, Any]] = []
        self.body = SimBody(self.config, self.world, self.renderer, self.statuses.append)
        self.object_body = self.world.scene.objects[0]
        self.rest_orientations = self.world.objects[0].rest_orientations
        self.mesh_vertices = np.concatenate(read_convex_parts(object_dir / "collision.obj"))
        # pybullet poses a body by its inertial frame (the centre of mass on the principal axes, which
        # the sim's URDF turns away from the mesh's axes), not by the mesh's own frame
        dynamics = p.getDynamicsInfo(self.object_body, -1, physicsClientId=self.world.client)
        self.mesh_in_inertial = np.linalg.inv(pose_from(np.asarray(dynamics[3]), np.asarray(dynamics[4])))
        self.world.start()

    def close(self) -> None:
        self.world.stop()
        self.body.close()
        self.renderer.close()

    # -- time and state -----------------------------------------------------------------------
    def wait(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass."""
        until = self.world.sim_time + seconds
        while self.world.sim_time < until:
            time.sleep(0.002)

    def on_physics(self, function: Callable[[], None]) -> None:
        """Run ``function`` on the physics thread and wait until it has run."""
        done = threading.Event()

        def command() -> None:
            try:
                function()
            finally:
                done.set()
        self.world.submit(command)
        while not done.wait(0.01):
            time.sleep(0.001)

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        position, orientation = self.world.latest.object_poses[0]
        return np.asarray(position), np.asarray(orientation)

    @property
    def rest_poses(self) -> int:
        """How many rest poses the sim lays this object in (``Placement.rest`` counts modulo this)."""
        return len(self.rest_orientations)

    def place(self, placement: Placement) -> None:
        """Lay the object in ``placement`` (dropped a few mm onto the table), arms tucked, gripper open."""
        euler = self.rest_orientations[placement.rest % self.rest_poses]
        orientation = p.getQuaternionFromEuler((euler[0], euler[1], placement.yaw))
        client, body = self.world.client, self.object_body

        def lay() -> None:
            p.resetBasePositionAndOrientation(body, [placement.x, placement.y, TABLE_TOP_Z + 0.3], orientation,
                                              physicsClientId=client)
            low = p.getAABB(body, physicsClientId=client)[0][2]
            p.resetBasePositionAndOrientation(body, [placement.x, placement.y, TABLE_TOP_Z + 0.3 - (low - TABLE_TOP_Z) + 0.003],
                                              orientation, physicsClientId=client)
            p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=client)
            p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=client)
        world = self.world

        def reset() -> None:
            """As a researcher resets the scene between trials: arms tucked, grippers open, object laid."""
            for side in ("l", "r"):
                for joint, value in zip(world.arm_joints[side], TUCKED[side]):
                    p.resetJointState(world.scene.robot, joint, value, physicsClientId=client)
                for joint in world.finger_joints[side]:
                    p.resetJointState(world.scene.robot, joint, GRIPPER_MAX_GAP / 2, physicsClientId=client)
                world.arms[side] = ArmMotion(command=np.array(TUCKED[side], dtype=float))
                world.gripper_target[side] = GRIPPER_MAX_GAP
                world.gripper_effort[side] = GRIP_EFFORT
            lay()
        self.on_physics(reset)
        self.wait(1.0)  # the object settles

    def mesh_in_world(self) -> np.ndarray:
        """The collision mesh's vertices where the object lies now (the sim's world frame)."""
        position, orientation = self.object_pose()
        mesh_to_world = pose_from(position, orientation) @ self.mesh_in_inertial
        return self.mesh_vertices @ mesh_to_world[:3, :3].T + mesh_to_world[:3, 3]

    # -- commands -------------------------------------------------------------------------------
    def reachable(self, side: str, pose: np.ndarray) -> bool:
        """Whether the arm's IK reaches ``pose`` (tool frame, base_link) from where it is now."""
        world, _status = self.body.goal_in_world(side, "base_link", pose[:3, 3], Rotation.from_matrix(pose[:3, :3]).as_quat())
        snapshot = self.world.latest
        current = {j: snapshot.joint_positions[j] for j in self.world.movable}
        return self.body.kinematics.solve(side, np.asarray(world[0]), np.asarray(world[1]), current) is not None

    def move(self, side: str, pose: np.ndarray) -> bool:
        """A pose goal for ``side``'s tool frame in base_link; True once the arm has got there."""
        world, status = self.body.goal_in_world(side, "base_link", pose[:3, 3], Rotation.from_matrix(pose[:3, :3]).as_quat())
        if not self.body.solve_and_move(side, world, status):
            return False
        self.wait(0.05)
        deadline = self.world.sim_time + ARM_TIMEOUT_S
        while self.world.arms[side].goal is not None and self.world.sim_time < deadline:
            time.sleep(0.002)
        self.wait(0.3)  # the servos settle on the last command
        # the commanded path ending is not the arm getting there: an arm blocked by the table or the
        # object ends its path elsewhere
        return self.world.arms[side].goal is None and self.at(side, pose)

    def at(self, side: str, pose: np.ndarray, tolerance_m: float = REACHED_TOLERANCE_M) -> bool:
        """Whether ``side``'s tool frame is within ``tolerance_m`` of ``pose``'s position."""
        return float(np.linalg.norm(self.tool_pose(side)[:3, 3] - pose[:3, 3])) <= tolerance_m

    def move_straight(self, side: str, pose: np.ndarray, step_m: float = STRAIGHT_STEP_M) -> bool:
        """``move`` along the straight line from where the tool is, in steps of at most ``step_m``.

        Each step's IK starts from the last one's joints, so the arm keeps its configuration; one
        joint-space move to a pose 10 cm away can take another IK branch and swing the arm under the
        table (an apple's grasp ended 12 cm below the table top, 28 cm from the apple).
        """
        start = self.tool_pose(side)[:3, 3]
        steps = max(1, math.ceil(float(np.linalg.norm(pose[:3, 3] - start)) / step_m))
        for step in range(1, steps + 1):
            waypoint = pose.copy()
            waypoint[:3, 3] = start + (pose[:3, 3] - start) * step / steps
            if not self.move(side, waypoint):
                return False
        return True

    def hover(self, side: str, pose: np.ndarray) -> bool:
        """From the tucked arm to ``pose`` high above the table: one joint-space move, and where the arm
        catches on the way (its elbow on the table's edge), straight on from where it stopped."""
        return self.move(side, pose) or self.move_straight(side, pose)

    def grip(self, side: str, gap: float) -> None:
        self.world.set_gripper(side, gap, GRIP_EFFORT)
        self.wait(0.8)

    def holding(self, side: str) -> bool:
        observation = (self.body.observe() or {})[side]
        return GraspRecorder.holding(observation)

    def tool_pose(self, side: str) -> np.ndarray:
        observation = (self.body.observe() or {})[side]
        return pose_from(observation.tool_position, observation.tool_orientation)

    def capture(self) -> Capture:
        return self.body.kinect_view_sync(in_base=True)

    # -- one grasp, start to finish ---------------------------------------------------------------
    def approach(self, side: str, grasp: np.ndarray) -> str | None:
        """Open, come in from 10 cm back along the tool's approach axis to ``grasp``; None once there,
        else why not."""
        pregrasp = grasp.copy()
        pregrasp[:3, 3] -= PREGRASP_BACKOFF_M * grasp[:3, 0]
        above = pregrasp.copy()  # from the tucked pose the joint-space path could sweep under the table
        above[2, 3] = max(above[2, 3], TABLE_Z_IN_BASE + HOVER_M)
        self.grip(side, GRIPPER_MAX_GAP)
        if not self.hover(side, above) or not self.move_straight(side, pregrasp):
            return APPROACH_FAILED
        if not self.move_straight(side, grasp):
            return "grasp pose not reached (blocked)"
        return None

    def close_and_lift(self, side: str, grasp: np.ndarray) -> None:
        """Close on what is between the fingers and lift it 15 cm straight up."""
        self.grip(side, 0.0)
        lifted = grasp.copy()
        lifted[2, 3] += LIFT_TO_M
        self.move_straight(side, lifted)

    def execute(self, side: str, grasp: np.ndarray) -> Outcome:
        """Open, approach from 10 cm back along the tool's approach axis, close, lift 15 cm, hold 2 s."""
        start_z = float(self.object_pose()[0][2])
        failure = self.approach(side, grasp)
        if failure is not None:
            return Outcome(False, failure)
        truth = grasp_against_truth(self, self.tool_pose(side))
        self.close_and_lift(side, grasp)
        self.wait(HOLD_S)
        rise = float(self.object_pose()[0][2]) - start_z
        if rise >= LIFT_SUCCESS_M and self.holding(side):
            return Outcome(True, "lifted and held", rise, truth)
        if rise >= LIFT_SUCCESS_M:  # up, but resting on the gripper rather than held between the fingers
            return Outcome(False, "lifted, not between the fingers", rise, truth)
        return Outcome(False, "not lifted" if self.holding(side) else "dropped", rise, truth)


def side_for(y: float) -> str:
    return "l" if y > 0 else "r"


# --- the sim's truth (for the log and the scripted participant's eyes) ---------------------------------

def widest_section_height(vertices: np.ndarray, closing: np.ndarray, along: np.ndarray, centre: np.ndarray,
                          tolerance: float = 0.002) -> float:
    """Where flat pads closing along ``closing`` (horizontal) first touch the object: the mean height of
    its outermost vertices on both sides, among those within the pads' width of ``centre``.

    A pad that closes above this height meets the object's upper flank, and the squeeze pushes the
    object down out of the fingers (a lying bottle, a fruit below its equator).
    """
    offsets = vertices[:, :2] - centre
    band = np.abs(offsets @ along) <= PAD_HALF_WIDTH_M
    if int(band.sum()) < 4:
        band = np.ones(len(vertices), dtype=bool)
    across = offsets[band] @ closing
    heights = vertices[band, 2]
    sides = [heights[across >= across.max() - tolerance], heights[across <= across.min() + tolerance]]
    return float(np.mean([side.mean() for side in sides]))



def grasp_against_truth(rig: SimRig, pose: np.ndarray) -> dict[str, float]:
    """Where a top-down grasp sits on the object as it truly lies (the sim's truth, for the log): metres
    from the object's middle between the fingers (tool y) and along the pads (tool z), the tool frame
    above the table and above the height where the pads first touch it."""
    vertices = rig.mesh_in_world() - np.array([0.0, 0.0, BASE_LINK_Z])
    local = (vertices - pose[:3, 3]) @ pose[:3, :3]
    closing, along = pose[:2, 1], pose[:2, 2]
    middle = np.array([(local[:, 1].min() + local[:, 1].max()) / 2, (local[:, 2].min() + local[:, 2].max()) / 2])
    truth: dict[str, float] = {"across_m": float(middle[0]), "along_m": float(middle[1]),
                               "tool_above_table_m": float(pose[2, 3] - TABLE_Z_IN_BASE)}
    if approach_tilt(pose) <= MAX_UPRIGHT_TILT and np.linalg.norm(closing) > 0.5 and np.linalg.norm(along) > 0.5:
        centre = pose[:2, 3] + middle[0] * pose[:2, 1] + middle[1] * pose[:2, 2]
        contact = widest_section_height(vertices, closing / np.linalg.norm(closing), along / np.linalg.norm(along), centre)
        truth["tool_above_widest_m"] = float(pose[2, 3] - contact)
    return truth


@contextmanager
def rig_for(object_dir: Path, seed: int) -> Iterator[SimRig]:
    rig = SimRig(object_dir, seed)
    try:
        yield rig
    finally:
        rig.close()

