"""Camera models: where each camera sits on the robot and how its image maps to rays."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from robot_bridge.sim.state import Pose

KINECT_FX_640 = 525.0  # openni_camera's uncalibrated default for 640x480


@dataclass(frozen=True)
class CameraModel:
    name: str
    optical_frame: str
    vertical_fov_deg: float
    near: float = 0.05
    far: float = 5.0

    def focal_px(self, height: int) -> float:
        return (height / 2) / math.tan(math.radians(self.vertical_fov_deg) / 2)


KINECT = CameraModel("head", "head_mount_kinect_rgb_optical_frame", math.degrees(2 * math.atan(240 / KINECT_FX_640)))
FOREARM_VFOV = math.degrees(2 * math.atan(math.tan(math.radians(45)) * 3 / 4))  # WGE100: 90 deg horizontal, 4:3
CAMERAS = {
    "head": KINECT,
    "l_forearm": CameraModel("l_forearm", "l_forearm_cam_optical_frame", FOREARM_VFOV, near=0.02),
    "r_forearm": CameraModel("r_forearm", "r_forearm_cam_optical_frame", FOREARM_VFOV, near=0.02),
}


def view_and_projection(camera: CameraModel, pose: Pose, width: int, height: int) -> tuple[list[float], list[float]]:
    """OpenGL matrices for a camera whose optical frame (z forward, y down) has world ``pose``."""
    position, orientation = np.asarray(pose[0]), pose[1]
    rotation = Rotation.from_quat(orientation).as_matrix()
    forward, down = rotation[:, 2], rotation[:, 1]
    view = p.computeViewMatrix(position.tolist(), (position + forward).tolist(), (-down).tolist())
    projection = p.computeProjectionMatrixFOV(camera.vertical_fov_deg, width / height, camera.near, camera.far)
    return list(view), list(projection)


def linear_depth(buffer: np.ndarray, camera: CameraModel) -> np.ndarray:
    """pybullet's non-linear depth buffer to metres along the optical axis."""
    near, far = camera.near, camera.far
    return far * near / (far - (far - near) * buffer)


def depth_to_points(depth: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Back-project a depth image (metres) to (H*W, 3) points in the optical frame."""
    height, width = depth.shape
    focal = camera.focal_px(height)
    cx, cy = width / 2 - 0.5, height / 2 - 0.5
    v, u = np.indices(depth.shape, dtype=np.float32)
    x = (u - cx) / focal * depth
    y = (v - cy) / focal * depth
    return np.stack([x, y, depth], axis=-1).reshape(-1, 3)
