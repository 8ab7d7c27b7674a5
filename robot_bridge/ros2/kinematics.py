"""Forward kinematics from a URDF string, in pure numpy.

On a ROS 2 robot reached from this machine there is no tf2_msgs wheel, so the bridge cannot read
``/tf``: it computes every link's pose itself from ``/robot_description`` and ``/joint_states``,
as robot_state_publisher would. Joints: revolute, continuous, prismatic and fixed (floating and
planar ones are held at their origin), with ``<mimic>``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

Pose = tuple[np.ndarray, np.ndarray]  # position (3,), quaternion xyzw (4,)
MOVING_KINDS = ("revolute", "continuous", "prismatic")


class UrdfError(ValueError):
    """The robot description cannot be used for forward kinematics; the message says why."""


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray  # 4x4, parent link frame -> joint frame at zero position
    axis: np.ndarray  # unit vector in the joint frame
    mimic: tuple[str, float, float] | None = None  # (joint, multiplier, offset)

    @property
    def moving(self) -> bool:
        return self.kind in MOVING_KINDS


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF's fixed-axis roll, pitch, yaw (about x, then y, then z) as a rotation matrix."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation about a unit axis."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def matrix_quaternion(rotation: np.ndarray) -> np.ndarray:
    """A rotation matrix as a unit quaternion (x, y, z, w), w >= 0."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def matrix_pose(transform: np.ndarray) -> Pose:
    return transform[:3, 3].copy(), matrix_quaternion(transform[:3, :3])


def _floats(text: str | None, count: int, default: float, what: str) -> np.ndarray:
    if text is None:
        return np.full(count, default)
    try:
        values = [float(v) for v in text.split()]
    except ValueError as exc:
        raise UrdfError(f"{what}: '{text}' is not {count} numbers") from exc
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise UrdfError(f"{what}: '{text}' is not {count} finite numbers")
    return np.array(values)


def _parse_joint(element: ElementTree.Element) -> UrdfJoint:
    name = element.get("name") or ""
    kind = element.get("type") or ""
    parent, child = element.find("parent"), element.find("child")
    if not name or parent is None or child is None or not parent.get("link") or not child.get("link"):
        raise UrdfError(f"joint '{name}' needs a name, a parent link and a child link")
    origin = np.eye(4)
    origin_element = element.find("origin")
    if origin_element is not None:
        origin[:3, 3] = _floats(origin_element.get("xyz"), 3, 0.0, f"joint {name} origin xyz")
        origin[:3, :3] = rpy_matrix(*_floats(origin_element.get("rpy"), 3, 0.0, f"joint {name} origin rpy"))
    axis_element = element.find("axis")
    axis = _floats(axis_element.get("xyz") if axis_element is not None else None, 3, 0.0, f"joint {name} axis")
    if axis_element is None:
        axis = np.array([1.0, 0.0, 0.0])  # URDF's default axis
    norm = float(np.linalg.norm(axis))
    if kind in MOVING_KINDS and norm < 1e-9:
        raise UrdfError(f"joint '{name}' has a zero axis")
    mimic_element = element.find("mimic")
    mimic = None
    if mimic_element is not None and mimic_element.get("joint"):
        multiplier = _floats(mimic_element.get("multiplier"), 1, 1.0, f"joint {name} mimic multiplier")[0]
        offset = _floats(mimic_element.get("offset"), 1, 0.0, f"joint {name} mimic offset")[0]
        mimic = (str(mimic_element.get("joint")), float(multiplier), float(offset))
    return UrdfJoint(name, kind, str(parent.get("link")), str(child.get("link")), origin, axis / (norm or 1.0), mimic)


class UrdfKinematics:
    """A robot's kinematic tree; link poses in the root link's frame (``base_footprint`` on the PR2)."""

    def __init__(self, urdf: str) -> None:
        try:
            robot = ElementTree.fromstring(urdf)
        except ElementTree.ParseError as exc:
            raise UrdfError(f"the robot description is not valid XML: {exc}") from exc
        if robot.tag != "robot":
            raise UrdfError(f"the robot description's root element is <{robot.tag}>, not <robot>")
        self.links = [str(link.get("name")) for link in robot.findall("link")]
        self.joints = {joint.name: joint for joint in (_parse_joint(e) for e in robot.findall("joint"))}
        children = {joint.child for joint in self.joints.values()}
        roots = [link for link in self.links if link not in children]
        if len(roots) != 1:
            raise UrdfError(f"the robot description needs exactly one root link, found {roots or 'none'}")
        self.root = roots[0]
        self._order = self._topological_order()

    def _topological_order(self) -> list[UrdfJoint]:
        """Joints ordered so that each parent link's pose is known before its children's."""
        by_parent: dict[str, list[UrdfJoint]] = {}
        for joint in self.joints.values():
            by_parent.setdefault(joint.parent, []).append(joint)
        order: list[UrdfJoint] = []
        frontier = [self.root]
        while frontier:
            link = frontier.pop()
            for joint in by_parent.get(link, []):
                order.append(joint)
                frontier.append(joint.child)
        if len(order) != len(self.joints):
            loose = sorted(set(self.joints) - {j.name for j in order})
            raise UrdfError(f"joints not connected to the root link {self.root}: {', '.join(loose)}")
        return order

    @property
    def moving_joints(self) -> list[str]:
        return [joint.name for joint in self._order if joint.moving and joint.mimic is None]

    def _value(self, joint: UrdfJoint, positions: Mapping[str, float]) -> float:
        if joint.mimic is not None:
            source, multiplier, offset = joint.mimic
            return float(positions.get(source, 0.0)) * multiplier + offset
        return float(positions.get(joint.name, 0.0))

    def joint_transform(self, joint: UrdfJoint, positions: Mapping[str, float]) -> np.ndarray:
        """Parent link frame -> child link frame at the joint's position (a missing joint reads 0)."""
        if not joint.moving:
            return joint.origin
        value = self._value(joint, positions)
        motion = np.eye(4)
        if joint.kind == "prismatic":
            motion[:3, 3] = joint.axis * value
        else:
            motion[:3, :3] = axis_angle_matrix(joint.axis, value)
        return joint.origin @ motion

    def link_transforms(self, positions: Mapping[str, float]) -> dict[str, np.ndarray]:
        """Every link's 4x4 pose in the root frame."""
        out = {self.root: np.eye(4)}
        for joint in self._order:
            out[joint.child] = out[joint.parent] @ self.joint_transform(joint, positions)
        return out

    def link_poses(self, positions: Mapping[str, float], frame: str | None = None,
                   links: Iterable[str] | None = None) -> dict[str, Pose]:
        """Each link's pose (all, or those of ``links`` that exist) in ``frame`` (default: the root)
        as (position, xyzw quaternion)."""
        transforms = self.link_transforms(positions)
        if frame is not None and frame not in transforms:
            raise UrdfError(f"unknown frame '{frame}'")
        inverse = np.linalg.inv(transforms[frame]) if frame is not None and frame != self.root else np.eye(4)
        wanted = transforms if links is None else [link for link in links if link in transforms]
        return {link: matrix_pose(inverse @ transforms[link]) for link in wanted}

    def joint_poses(self, positions: Mapping[str, float], moving: bool) -> list[tuple[str, str, Pose]]:
        """(parent, child, child-in-parent pose) per joint: the moving ones (for /tf) or the fixed ones (/tf_static)."""
        return [(joint.parent, joint.child, matrix_pose(self.joint_transform(joint, positions)))
                for joint in self._order if joint.moving == moving]
