"""Inverse kinematics for one PR2 arm: damped least squares on a private kinematic copy of the robot.

It runs in the caller's thread on its own pybullet client, so a pose goal is checked (finite,
reachable within the joint limits) before anything moves.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

ARM_JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "upper_arm_roll", "elbow_flex", "forearm_roll", "wrist_flex", "wrist_roll")
POSITION_TOLERANCE = 0.005  # m
ORIENTATION_TOLERANCE = 0.05  # rad


@dataclass(frozen=True)
class IkResult:
    joint_positions: np.ndarray  # (7,) for the arm, in ARM_JOINT_NAMES order
    position_error: float
    orientation_error: float


class ArmKinematics:
    def __init__(self, robot_urdf: Path) -> None:
        self.client = p.connect(p.DIRECT)
        self.robot = p.loadURDF(str(robot_urdf), useFixedBase=True, physicsClientId=self.client)
        self.joint_index: dict[str, int] = {}
        self.link_index: dict[str, int] = {}
        self.limits: dict[int, tuple[float, float] | None] = {}
        self.movable: list[int] = []
        for index in range(p.getNumJoints(self.robot, physicsClientId=self.client)):
            info = p.getJointInfo(self.robot, index, physicsClientId=self.client)
            self.joint_index[info[1].decode()] = index
            self.link_index[info[12].decode()] = index
            if info[2] != p.JOINT_FIXED:
                self.movable.append(index)
                self.limits[index] = (info[8], info[9]) if info[8] < info[9] else None
        self._rng = np.random.default_rng(0)

    def arm_joints(self, side: str) -> list[int]:
        return [self.joint_index[f"{side}_{name}_joint"] for name in ARM_JOINT_NAMES]

    def close(self) -> None:
        p.disconnect(self.client)

    def forward(self, side: str, joint_positions: dict[int, float]) -> tuple[np.ndarray, np.ndarray]:
        for joint, value in joint_positions.items():
            p.resetJointState(self.robot, joint, value, physicsClientId=self.client)
        state = p.getLinkState(self.robot, self.link_index[f"{side}_gripper_tool_frame"], computeForwardKinematics=True,
                               physicsClientId=self.client)
        return np.asarray(state[4]), np.asarray(state[5])

    def solve(self, side: str, position: np.ndarray, orientation: np.ndarray, current: dict[int, float],
              attempts: int = 6, iterations: int = 120) -> IkResult | None:
        """Joint positions putting ``{side}_gripper_tool_frame`` at the world pose, or None if unreachable.

        ``current`` holds every movable joint's present value: the first attempt starts there (so
        the arm moves the least), later ones from random seeds within the limits.
        """
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(orientation))):
            raise ValueError("pose contains NaN or infinity")
        norm = float(np.linalg.norm(orientation))
        if norm < 1e-6:
            raise ValueError("orientation quaternion has zero length")
        target_rotation = Rotation.from_quat(orientation / norm)
        joints = self.arm_joints(side)
        tool = self.link_index[f"{side}_gripper_tool_frame"]
        state = dict(current)
        for joint, value in state.items():
            p.resetJointState(self.robot, joint, value, physicsClientId=self.client)
        best: IkResult | None = None
        for attempt in range(attempts):
            if attempt == 0:
                q = np.array([state[j] for j in joints])
            else:
                q = np.array([self._rng.uniform(*(self.limits[j] or (-np.pi, np.pi))) for j in joints])
            result = self._descend(joints, tool, q, np.asarray(position, dtype=float), target_rotation, iterations)
            if best is None or result.position_error + 0.1 * result.orientation_error < best.position_error + 0.1 * best.orientation_error:
                best = result
            if result.position_error < POSITION_TOLERANCE and result.orientation_error < ORIENTATION_TOLERANCE:
                return result
        log.debug("IK failed: best position error %.3f m, orientation %.3f rad", best.position_error if best else -1,
                  best.orientation_error if best else -1)
        return None

    def _descend(self, joints: list[int], tool: int, q: np.ndarray, target: np.ndarray, target_rotation: Rotation,
                 iterations: int) -> IkResult:
        columns = [self.movable.index(j) for j in joints]
        zeros = [0.0] * len(self.movable)
        damping = 0.05
        error_p, error_r = np.inf, np.inf
        for _ in range(iterations):
            for joint, value in zip(joints, q):
                p.resetJointState(self.robot, joint, float(value), physicsClientId=self.client)
            link = p.getLinkState(self.robot, tool, computeForwardKinematics=True, physicsClientId=self.client)
            delta_p = target - np.asarray(link[4])
            delta_r = (target_rotation * Rotation.from_quat(link[5]).inv()).as_rotvec()
            error_p, error_r = float(np.linalg.norm(delta_p)), float(np.linalg.norm(delta_r))
            if error_p < POSITION_TOLERANCE * 0.2 and error_r < ORIENTATION_TOLERANCE * 0.2:
                break
            all_q = [p.getJointState(self.robot, j, physicsClientId=self.client)[0] for j in self.movable]
            linear, angular = p.calculateJacobian(self.robot, tool, [0, 0, 0], all_q, zeros, zeros, physicsClientId=self.client)
            jacobian = np.vstack([np.asarray(linear)[:, columns], 0.3 * np.asarray(angular)[:, columns]])
            error = np.concatenate([delta_p, 0.3 * delta_r])
            step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + damping**2 * np.eye(6), error)
            largest = np.max(np.abs(step))
            if largest > 0.3:
                step *= 0.3 / largest
            q = self._clamp(joints, q + step)
        return IkResult(q, error_p, error_r)

    def _clamp(self, joints: list[int], q: np.ndarray) -> np.ndarray:
        out = q.copy()
        for i, joint in enumerate(joints):
            limits = self.limits[joint]
            if limits is None:
                out[i] = (out[i] + np.pi) % (2 * np.pi) - np.pi
            else:
                out[i] = np.clip(out[i], limits[0], limits[1])
        return out
