"""The scripted crowd: a participant's picks on the teleop page, become grasp records.

A scripted participant picks each object a few times through the robot's own commands (top-down
pose goals and gripper commands, as the teleop page sends them), from random rest poses; after each
lift the head Kinect view is captured and the held object segmented exactly as the bridge's grasp
recorder does. The successful picks are written as a dataset folder (``crowdgrasp dataset import``).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from bench.grasp_eval.rig import (
    FINGER_CLEARANCE_M,
    LIFT_SUCCESS_M,
    MIN_PAD_OVERLAP_M,
    PAD_COVER_M,
    PAD_TIP_PAST_TOOL_M,
    PALM_BEHIND_TOOL_M,
    PALM_CLEARANCE_M,
    TABLE_Z_IN_BASE,
    Placement,
    SimRig,
    pose_from,
    side_for,
    top_down,
    widest_section_height,
)
from robot_bridge.pcd import write_pcd
from robot_bridge.perception import gripper_filter_boxes, segment_nearest_object
from robot_bridge.sim.physics import SPAWN_AREA
from robot_bridge.sim.scene import TABLE_TOP_Z

log = logging.getLogger(__name__)


def footprint_yaw(vertices: np.ndarray) -> float:
    """The yaw of ``top_down`` that closes the fingers across the narrowest horizontal side of the
    object whose vertices these are (the tool's fingers close along its y axis, across the long one)."""
    xy = vertices[:, :2] - vertices[:, :2].mean(axis=0)
    _, vectors = np.linalg.eigh(xy.T @ xy)
    long_axis = vectors[:, 1]
    return float(math.atan2(long_axis[1], long_axis[0]))


def participant_grasp(rig: SimRig) -> tuple[str, np.ndarray]:
    """What a participant does on the teleop page: the gripper straight down over the object's middle,
    fingers across its narrow side, the pads lowered past its widest section (the sim's truth stands in
    for their eyes: a person watches the fingers in the forearm camera and stops them beside the object).

    The pads reach only 5 mm past the tool frame (they run 4.5 cm back from there towards the palm), so
    the tool frame goes a centimetre below the widest section, no lower than the table allows, at least
    3.5 cm below the top (pads well down a tall object) and no deeper than keeps the palm above it.
    """
    vertices = rig.mesh_in_world()
    yaw = footprint_yaw(vertices)
    closing, along = np.array([-math.sin(yaw), math.cos(yaw)]), np.array([math.cos(yaw), math.sin(yaw)])
    across, lengthwise = vertices[:, :2] @ closing, vertices[:, :2] @ along
    centre = (closing * (across.min() + across.max()) / 2 + along * (lengthwise.min() + lengthwise.max()) / 2)
    height = float(vertices[:, 2].max()) - TABLE_TOP_Z
    contact = widest_section_height(vertices, closing, along, centre) - TABLE_TOP_Z
    depth = min(contact - PAD_COVER_M + PAD_TIP_PAST_TOOL_M, height - MIN_PAD_OVERLAP_M)
    depth = max(depth, FINGER_CLEARANCE_M, height - PALM_BEHIND_TOOL_M + PALM_CLEARANCE_M)
    return side_for(float(centre[1])), pose_from(np.array([centre[0], centre[1], TABLE_Z_IN_BASE + depth]), top_down(yaw))


def capture_held(rig: SimRig, side: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The held object's cloud, as the bridge's grasp recorder segments it: the whole head view, the
    robot's gripper and forearm boxed out, the cluster nearest the tool frame."""
    observation = (rig.body.observe() or {})[side]
    capture = rig.capture()
    robot_boxes, keep_boxes = gripper_filter_boxes(side, observation.gap)
    segmentation = segment_nearest_object(capture.points, capture.colours, observation.tool_position,
                                          np.random.default_rng(0), robot_boxes, keep_boxes, capture.link_poses)
    if segmentation is None:
        return None
    return segmentation.points, segmentation.colours


@dataclass
class CrowdRecord:
    label: str
    cloud_pcd: bytes
    gripper_pose: dict[str, Any]  # {"frame", "position", "orientation"} in base_link, as the recorder writes it
    rest: int = 0  # the rest pose the object lay in (index into ``SimRig.rest_orientations``)


def participant_pick(rig: SimRig, placement: Placement) -> CrowdRecord | None:
    """One pick from ``placement`` as a participant makes it; its record if lifted and still held."""
    rig.place(placement)
    side, grasp = participant_grasp(rig)
    start_z = float(rig.object_pose()[0][2])
    if rig.approach(side, grasp) is not None:
        return None
    rig.close_and_lift(side, grasp)
    if float(rig.object_pose()[0][2]) - start_z < LIFT_SUCCESS_M / 2 or not rig.holding(side):
        return None
    held = capture_held(rig, side)
    rig.wait(0.5)  # the recorder's success: still held half a second after the capture
    if held is None or not rig.holding(side):
        return None
    tool = rig.tool_pose(side)
    position, orientation = tool[:3, 3], Rotation.from_matrix(tool[:3, :3]).as_quat()
    return CrowdRecord(rig.name, write_pcd(*held), {
        "frame": "base_link", "position": [float(v) for v in position], "orientation": [float(v) for v in orientation]},
        placement.rest)


def crowd_picks(rig: SimRig, picks: int, rng: np.random.Generator) -> tuple[list[CrowdRecord], int]:
    """``picks`` attempts; the records of those lifted and held, and the attempts.

    A crowd sees each object lying every way it can: the picks take the object's rest poses in turn
    (an equal share of the attempts each), at a random yaw and place.
    """
    records: list[CrowdRecord] = []
    for number in range(picks):
        placement = replace(random_placement(rng), rest=number % rig.rest_poses)
        record = participant_pick(rig, placement)
        log.info("crowd: %s in rest pose %d: %s", rig.name, placement.rest, "held" if record else "not held")
        if record is not None:
            records.append(record)
    return records, picks


def random_placement(rng: np.random.Generator) -> Placement:
    """A rest pose, a yaw anywhere, a position anywhere in the table's spawn area."""
    return Placement(int(rng.integers(3)), float(rng.uniform(-math.pi, math.pi)),
                     float(rng.uniform(*SPAWN_AREA[0])), float(rng.uniform(*SPAWN_AREA[1])))


def write_dataset(records: list[CrowdRecord], directory: Path) -> None:
    """The records as a dataset folder ``crowdgrasp dataset import`` reads (clouds in base_link, +z up)."""
    import csv

    from backend.core.csv_safety import guard_record

    directory.mkdir(parents=True, exist_ok=True)
    with (directory / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["cloud", "label", "grasp_pose", "up"])
        writer.writeheader()
        for number, record in enumerate(records):
            name = f"{record.label}-{number:03d}.pcd"
            (directory / name).write_bytes(record.cloud_pcd)
            writer.writerow(guard_record({"cloud": name, "label": record.label,
                                          "grasp_pose": json.dumps(record.gripper_pose), "up": "0 0 1"}))


