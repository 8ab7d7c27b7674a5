"""A PR2 stand-in URDF with the real robot's kinematic chain (pr2_description, melodic 1.13.1).

Links are primitive shapes (fast to simulate and render); joint origins, axes, limits and masses
follow ../shared/reference/pr2.md. The gripper is a parallel-jaw stand-in: two prismatic pads
whose gap is the PR2's ``{s}_gripper_joint`` (0 to 0.09 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

# Arm velocity limits are already multiplied by pr2_description's VELOCITY_LIMIT_SCALE (0.6).
ARM_JOINTS = (
    # name, parent suffix, child, origin xyz, axis, (lower, upper) or None for continuous, velocity, effort
    ("shoulder_pan", "torso_lift_link", "shoulder_pan_link", None, (0, 0, 1), None, 2.088, 30.0),
    ("shoulder_lift", "shoulder_pan_link", "shoulder_lift_link", (0.1, 0, 0), (0, 1, 0), (-0.5236, 1.3963), 2.082, 30.0),
    ("upper_arm_roll", "shoulder_lift_link", "upper_arm_roll_link", (0, 0, 0), (1, 0, 0), None, 3.27, 30.0),
    ("elbow_flex", "upper_arm_roll_link", "elbow_flex_link", (0.4, 0, 0), (0, 1, 0), (-2.3213, 0.0), 3.3, 30.0),
    ("forearm_roll", "elbow_flex_link", "forearm_roll_link", (0, 0, 0), (1, 0, 0), None, 3.6, 30.0),
    ("wrist_flex", "forearm_roll_link", "wrist_flex_link", (0.321, 0, 0), (0, 1, 0), (-2.18, 0.0), 3.078, 10.0),
    ("wrist_roll", "wrist_flex_link", "wrist_roll_link", (0, 0, 0), (1, 0, 0), None, 3.6, 10.0),
)
GRIPPER_MAX_GAP = 0.09
PAD_X = 0.168  # fingertip pads sit 0.07691 + 0.09137 ahead of the palm
TOOL_X = 0.18


def arm_limits(side: str, joint: str) -> tuple[float, float] | None:
    """Hard limits; the pan and roll limits are reflected between the arms."""
    reflect = 1.0 if side == "l" else -1.0
    if joint == "shoulder_pan":
        centre = reflect * math.pi / 4
        return (centre - 1.5, centre + 1.5)
    if joint == "upper_arm_roll":
        centre = reflect * 1.55
        return (centre - 2.35, centre + 2.35)
    for name, *_rest, limits, _v, _e in ARM_JOINTS:
        if name == joint:
            return limits
    raise KeyError(joint)


@dataclass
class _Link:
    name: str
    mass: float = 0.0
    visual: str = ""
    collision: str = ""


@dataclass
class _Builder:
    links: list[str] = field(default_factory=list)
    joints: list[str] = field(default_factory=list)

    def link(self, name: str, mass: float = 0.0, geometry: tuple[str, tuple[float, ...], tuple[float, ...]] | None = None,
             colour: str = "grey", collide: bool = True) -> None:
        """A link with one primitive, placed at ``origin``; massless links are frames."""
        body = []
        if mass <= 0:
            mass, inertia = 0.001, (1e-6, 1e-6, 1e-6)
            xyz: tuple[float, ...] = (0.0, 0.0, 0.0)
        if geometry is not None:
            kind, size, xyz = geometry
            inertia = _inertia(kind, size, mass)
            shape = _shape(kind, size)
            rpy = "0 1.5707963 0" if kind == "xcyl" else "0 0 0"
            origin = f'<origin xyz="{_fmt(xyz)}" rpy="{rpy}"/>'
            body.append(f'<visual>{origin}<geometry>{shape}</geometry><material name="{colour}"/></visual>')
            if collide:
                body.append(f"<collision>{origin}<geometry>{shape}</geometry></collision>")
        elif mass > 0.001:
            inertia = (mass * 1e-3,) * 3
            xyz = (0.0, 0.0, 0.0)
        com = _fmt(geometry[2]) if geometry is not None else "0 0 0"
        body.insert(0, f'<inertial><origin xyz="{com}"/><mass value="{mass:.6g}"/>'
                       f'<inertia ixx="{inertia[0]:.6g}" ixy="0" ixz="0" iyy="{inertia[1]:.6g}" iyz="0" izz="{inertia[2]:.6g}"/></inertial>')
        self.links.append(f'<link name="{name}">{"".join(body)}</link>')

    def joint(self, name: str, kind: str, parent: str, child: str, xyz: tuple[float, ...] = (0, 0, 0),
              rpy: tuple[float, ...] = (0, 0, 0), axis: tuple[float, ...] | None = None,
              limits: tuple[float, float] | None = None, velocity: float = 1.0, effort: float = 100.0, damping: float = 0.1) -> None:
        parts = [f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>',
                 f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>']
        if axis is not None:
            parts.append(f'<axis xyz="{_fmt(axis)}"/>')
        if kind in ("revolute", "prismatic"):
            assert limits is not None
            parts.append(f'<limit lower="{limits[0]:.6g}" upper="{limits[1]:.6g}" velocity="{velocity}" effort="{effort}"/>')
        elif kind == "continuous":
            parts.append(f'<limit velocity="{velocity}" effort="{effort}"/>')
        if kind != "fixed":
            parts.append(f'<dynamics damping="{damping}"/>')
        parts.append("</joint>")
        self.joints.append("".join(parts))


def _fmt(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _shape(kind: str, size: tuple[float, ...]) -> str:
    if kind == "box":
        return f'<box size="{_fmt(size)}"/>'
    if kind in ("cyl", "xcyl"):
        return f'<cylinder radius="{size[0]:.6g}" length="{size[1]:.6g}"/>'
    return f'<sphere radius="{size[0]:.6g}"/>'


def _inertia(kind: str, size: tuple[float, ...], mass: float) -> tuple[float, float, float]:
    if kind == "box":
        x, y, z = size
        return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)
    if kind in ("cyl", "xcyl"):
        r, length = size
        axial, radial = mass * r * r / 2, mass * (3 * r * r + length * length) / 12
        return (axial, radial, radial) if kind == "xcyl" else (radial, radial, axial)
    r = size[0]
    return (0.4 * mass * r * r,) * 3


MATERIALS = {
    "white": "0.92 0.92 0.92 1",
    "grey": "0.55 0.57 0.6 1",
    "dark": "0.18 0.18 0.2 1",
    "blue": "0.25 0.35 0.6 1",
    "black": "0.05 0.05 0.05 1",
}


def pr2_urdf(torso_default: float = 0.0) -> str:
    """The stand-in URDF as a string."""
    b = _Builder()
    b.link("base_footprint")
    b.link("base_link", 116.0, ("box", (0.65, 0.65, 0.23), (-0.061, 0, 0.1465)), "dark")
    b.joint("base_footprint_joint", "fixed", "base_footprint", "base_link", (0, 0, 0.051))
    b.link("torso_lift_link", 36.248, ("box", (0.28, 0.5, 0.32), (-0.05, 0, 0.05)), "white")
    b.joint("torso_lift_joint", "prismatic", "base_link", "torso_lift_link", (-0.05, 0, 0.739675), axis=(0, 0, 1),
            limits=(0.0, 0.33), velocity=0.013, effort=10000, damping=20000)
    # a column from the base to the torso, on the base so it stays put as the torso rises
    b.link("torso_column_link", 10.0, ("box", (0.2, 0.3, 0.6), (0, 0, 0)), "grey", collide=False)
    b.joint("torso_column_joint", "fixed", "base_link", "torso_column_link", (-0.1, 0, 0.52))
    b.link("head_pan_link", 6.339, ("box", (0.12, 0.2, 0.1), (0, 0, 0.03)), "white", collide=False)
    b.joint("head_pan_joint", "revolute", "torso_lift_link", "head_pan_link", (-0.01707, 0, 0.38145), axis=(0, 0, 1),
            limits=(-3.007, 3.007), velocity=6.0, effort=2.645, damping=0.5)
    b.link("head_tilt_link", 4.479, ("box", (0.16, 0.34, 0.12), (0.01, 0, 0.03)), "white", collide=False)
    b.joint("head_tilt_joint", "revolute", "head_pan_link", "head_tilt_link", (0.068, 0, 0), axis=(0, 1, 0),
            limits=(-0.471238, 1.39626), velocity=5.0, effort=18, damping=10)
    b.link("head_plate_frame")
    b.joint("head_plate_frame_joint", "fixed", "head_tilt_link", "head_plate_frame", (0.0232, 0, 0.0645))
    b.link("head_mount_link", 0.5, ("box", (0.06, 0.06, 0.12), (-0.03, 0, 0.06)), "dark", collide=False)
    b.joint("head_mount_joint", "fixed", "head_plate_frame", "head_mount_link", (-0.138, 0, 0.091))
    b.link("head_mount_kinect_ir_link", 0.2, ("box", (0.06, 0.28, 0.04), (0, -0.0125, 0)), "black", collide=False)
    b.joint("head_mount_kinect_ir_joint", "fixed", "head_mount_link", "head_mount_kinect_ir_link", (-0.032267, 0.0125, 0.136453))
    b.link("head_mount_kinect_ir_optical_frame")
    b.joint("head_mount_kinect_ir_optical_frame_joint", "fixed", "head_mount_kinect_ir_link",
            "head_mount_kinect_ir_optical_frame", (0, 0.01, 0), (-math.pi / 2, 0, -math.pi / 2))
    b.link("head_mount_kinect_rgb_link")
    b.joint("head_mount_kinect_rgb_joint", "fixed", "head_mount_kinect_ir_link", "head_mount_kinect_rgb_link", (0, -0.03, 0))
    b.link("head_mount_kinect_rgb_optical_frame")
    b.joint("head_mount_kinect_rgb_optical_frame_joint", "fixed", "head_mount_kinect_rgb_link",
            "head_mount_kinect_rgb_optical_frame", (0, 0, 0), (-math.pi / 2, 0, -math.pi / 2))
    for side in ("l", "r"):
        _arm(b, side)
    materials = "".join(f'<material name="{n}"><color rgba="{c}"/></material>' for n, c in MATERIALS.items())
    # one element per line: pybullet's URDF parser loses links on very long lines
    return "\n".join(['<?xml version="1.0"?>', '<robot name="pr2">', materials, *b.links, *b.joints, "</robot>"])


def _arm(b: _Builder, side: str) -> None:
    reflect = 1.0 if side == "l" else -1.0
    geometry = {
        "shoulder_pan_link": (25.799, ("box", (0.2, 0.16, 0.3), (0.0, 0, -0.05)), "white", False),
        "shoulder_lift_link": (2.75, ("cyl", (0.07, 0.16), (0.0, 0, 0)), "grey", False),
        "upper_arm_roll_link": (0.1, None, "grey", False),
        "elbow_flex_link": (6.018 + 1.903, ("xcyl", (0.055, 0.3), (-0.2, 0, 0)), "white", True),
        "forearm_roll_link": (2.58, ("xcyl", (0.045, 0.24), (0.15, 0, 0)), "grey", True),
        "wrist_flex_link": (0.614, ("cyl", (0.03, 0.06), (0, 0, 0)), "dark", True),
        "wrist_roll_link": (0.1, None, "dark", False),
    }
    for joint, parent, child, xyz, axis, _limits, velocity, effort in ARM_JOINTS:
        parent_name = parent if parent == "torso_lift_link" else f"{side}_{parent}"
        mass, geo, colour, collide = geometry[child]
        b.link(f"{side}_{child}", mass, geo, colour, collide)
        origin = xyz if xyz is not None else (0, reflect * 0.188, 0)
        limits = arm_limits(side, joint)
        kind = "revolute" if limits is not None else "continuous"
        b.joint(f"{side}_{joint}_joint", kind, parent_name, f"{side}_{child}", origin, axis=axis, limits=limits,
                velocity=velocity, effort=effort, damping=1.0)
    b.link(f"{side}_gripper_palm_link", 0.58, ("box", (0.1, 0.07, 0.05), (0.06, 0, 0)), "grey", True)
    b.joint(f"{side}_gripper_palm_joint", "fixed", f"{side}_wrist_roll_link", f"{side}_gripper_palm_link")
    b.link(f"{side}_gripper_tool_frame")
    b.joint(f"{side}_gripper_tool_joint", "fixed", f"{side}_gripper_palm_link", f"{side}_gripper_tool_frame", (TOOL_X, 0, 0))
    for finger, sign in (("l", 1.0), ("r", -1.0)):
        # the pad's inner face is at the joint origin; the joint value is half the gap
        b.link(f"{side}_gripper_{finger}_finger_tip_link", 0.2153,
               ("box", (0.05, 0.012, 0.024), (-0.008, sign * 0.006, 0)), "dark", True)
        b.joint(f"{side}_gripper_{finger}_finger_tip_joint", "prismatic", f"{side}_gripper_palm_link",
                f"{side}_gripper_{finger}_finger_tip_link", (PAD_X, 0, 0), axis=(0, sign, 0),
                limits=(0.0, GRIPPER_MAX_GAP / 2), velocity=0.1, effort=1000, damping=10)
    # forearm camera (WGE100) on the forearm roll link
    b.link(f"{side}_forearm_cam_frame")
    b.joint(f"{side}_forearm_cam_frame_joint", "fixed", f"{side}_forearm_roll_link", f"{side}_forearm_cam_frame",
            (0.135, 0, 0.044), (-reflect * math.pi / 2, math.radians(-32.25), 0))
    b.link(f"{side}_forearm_cam_optical_frame")
    b.joint(f"{side}_forearm_cam_optical_frame_joint", "fixed", f"{side}_forearm_cam_frame",
            f"{side}_forearm_cam_optical_frame", (0, 0, 0), (-math.pi / 2, 0, -math.pi / 2))
