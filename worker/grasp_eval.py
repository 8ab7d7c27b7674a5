"""Recognise, then grasp: does the crowd's grasp database make the simulated PR2 pick objects up?

``crowdgrasp grasp-eval`` runs the whole loop in one process, in a throw-away data folder:

1. **The crowd's records.** A scripted participant picks each object a few times through the robot's
   own commands (top-down pose goals and gripper commands, as the teleop page sends them), from
   random rest poses; after each lift the head Kinect view is captured and the held object segmented
   exactly as the bridge's grasp recorder does, and the successful picks become grasp records in the
   database through the dataset import.
2. **The models.** The worker's build (Algorithm 1) turns those records into object models.
3. **The trials.** Each trial lays one object in a new pose (one of its rest poses, yaw anywhere,
   anywhere in the spawn area of the table), captures the head Kinect cloud with the arms tucked,
   segments the tabletop, recognises the segment, and executes the best-ranked *reachable* grasp the
   recognition returns in the query frame. A trial succeeds when the object is lifted 10 cm and still
   held 2 s later. Every executed grasp's outcome goes back to its model's grasp statistics
   (``backend.services.object_models.record_grasp_outcome``), so a grasp that failed ranks lower next time.
   Two baselines run on the very same placements: a top-down grasp at the segment's centroid, and the
   model's best grasp as its record holds it (the pose in the record's own frame, no model transform).

The physics runs without real time (as fast as the CPU steps it); what costs is the 640x480 Kinect
render (pybullet TinyRenderer, ~140 ms a frame) and the registrations.
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import click
import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from robot_bridge.config import BridgeConfig, default_objects_dir
from robot_bridge.pcd import write_pcd
from robot_bridge.perception import gripper_filter_boxes, segment_nearest_object
from robot_bridge.recorder import Capture, GraspRecorder
from robot_bridge.sim.objects import read_convex_parts
from robot_bridge.sim.physics import SPAWN_AREA, TUCKED, ArmMotion, SimWorld
from robot_bridge.sim.pr2_urdf import GRIPPER_MAX_GAP, PAD_X, TOOL_X
from robot_bridge.sim.render import Renderer
from robot_bridge.sim.robot import SimBody
from robot_bridge.sim.scene import TABLE_CENTRE, TABLE_TOP_Z

log = logging.getLogger(__name__)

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
# graspable by the PR2's 9 cm parallel gripper in every rest pose (the clamps, hammer and tools lie too
# flat or too wide for a top-down pinch; the crowd would not manage them either)
# (a mix first: boxy, round, elongated; ``--objects N`` takes the first N)
DEFAULT_OBJECTS = ("soap", "plastic_apple", "glue_1", "plastic_plum", "correction_fluid", "large_marker",
                   "plastic_orange", "blue_cup", "plastic_lemon", "plastic_peach", "repellent", "shampoo")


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


# --- the crowd: a scripted participant's picks become grasp records -----------------------------------

def footprint_yaw(vertices: np.ndarray) -> float:
    """The yaw of ``top_down`` that closes the fingers across the narrowest horizontal side of the
    object whose vertices these are (the tool's fingers close along its y axis, across the long one)."""
    xy = vertices[:, :2] - vertices[:, :2].mean(axis=0)
    _, vectors = np.linalg.eigh(xy.T @ xy)
    long_axis = vectors[:, 1]
    return float(math.atan2(long_axis[1], long_axis[0]))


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


# --- the database: import the crowd's records, build the models -----------------------------------------

def store_and_build(records: list[CrowdRecord], settings: Any, dataset_dir: Path) -> dict[str, Any]:
    """Import the records into the database (as ``crowdgrasp dataset import`` does) and run the worker's
    model build over them (as ``crowdgrasp models build`` does); returns the build's result."""
    from backend.core.blobstore import BlobStore
    from backend.core.db import session_scope, utcnow
    from backend.core.migrate import upgrade
    from backend.models import Job, JobKind, JobStatus
    from backend.services.datasets import import_folder
    from worker.tasks import JobProgress, run_build

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.sqlalchemy_url)
    write_dataset(records, dataset_dir)
    with session_scope(settings.sqlalchemy_url) as db:
        report = import_folder(db, BlobStore(settings.blob_root), dataset_dir, settings)
        if report.problems:
            raise RuntimeError(f"the crowd's records did not import: {'; '.join(report.problems[:5])}")
        params: dict[str, Any] = {"study_id": None, "mode": "full"}
        job = Job(kind=JobKind.model_build, params=params, status=JobStatus.running, started_at=utcnow())
        db.add(job)
        db.flush()
        job_id = job.id
    result: dict[str, Any] = run_build(job_id, params, settings, JobProgress(None, job_id, settings.sqlalchemy_url))
    if result.get("status") != "succeeded":
        raise RuntimeError(f"the model build failed: {result.get('error')}")
    return result


@dataclass
class Recognised:
    label: str
    model_id: int | None
    #: per model registered as this label, best registration first: its grasps in the query frame
    #: (base_link), ranked, each with the ``model_id`` whose statistics it belongs to
    grasp_groups: list[list[dict[str, Any]]]
    seconds: float

    @property
    def grasps(self) -> list[dict[str, Any]]:
        return [g for group in self.grasp_groups for g in group]


def recognise(settings: Any, points: np.ndarray, colours: np.ndarray) -> Recognised:
    """Recognise a segment against the active models, as the recognition service does (open set on).

    The winning model's grasps come first (what the service returns); an object seen in several rest
    poses has a model per pose, and the other models of the same label that the recognition registered
    follow, each carried into the query frame by its own registration, so that when none of the
    winner's grasps is reachable the crowd's other grasps of the object are tried before giving up.
    The models registered upright (the query's rest pose) come before those of other rest poses, the
    winner among them only when it is upright too.
    """
    from backend.core.blobstore import BlobStore
    from backend.core.db import session_scope
    from worker.perception.cloud import Cloud
    from worker.perception.grasps import rank_grasps
    from worker.perception.recognition import recognize
    from worker.tasks import active_index

    t0 = time.perf_counter()
    with session_scope(settings.sqlalchemy_url) as db:
        _rows, index = active_index(db, BlobStore(settings.blob_root))
    query = Cloud(points.astype(np.float64), colours.astype(np.float64) / 255.0)
    result = recognize(query, index)
    model_id = int(result.model_id) if result.model_id not in (None, "") else None
    models = {m.model.model_id: m.model for m in index.models}
    registered: list[tuple[str, np.ndarray]] = []  # (model id, model frame -> query frame), best first
    if model_id is not None and result.transformation is not None:
        registered.append((str(result.model_id), result.transformation))
        others = [c for c in result.candidates if c.label == result.label and c.model_id != result.model_id]
        others += register_rest(query, index, result.label, {c.model_id for c in result.candidates})
        registered += [(c.model_id, np.linalg.inv(c.transformation)) for c in sorted(others, key=lambda c: c.s_err)
                       if c.model_id in models]
    groups: list[list[dict[str, Any]]] = []
    stood_up: list[list[dict[str, Any]]] = []
    other_poses: list[list[dict[str, Any]]] = []

    def grasps_through(registered_id: str, transform: np.ndarray) -> list[dict[str, Any]]:
        model = models[registered_id]
        return [{**g.to_dict(), "model_id": int(registered_id)} for g in rank_grasps([g.transformed(transform) for g in model.grasps])]

    for registered_id, to_query in registered:
        model = models[registered_id]
        centre = model.cloud.points.mean(axis=0)
        upright = level_with_query(upright_transform(to_query, centre), model.cloud.points, query.points)
        # a model registered upright shows the object in the query's rest pose, and its grasps are the
        # crowd's for that pose; another pose's grasps, turned with it, come from the side or below
        in_query_pose = registration_tilt(upright) <= MAX_UPRIGHT_TILT
        (groups if in_query_pose else other_poses).append(grasps_through(registered_id, upright))
        if not in_query_pose:
            stood = stood_upright_if_same_height(to_query, centre, model.cloud.points, query.points)
            if stood is not None:
                stood_up.append(grasps_through(registered_id, stood))
    return Recognised(result.label, model_id, groups + stood_up + other_poses, time.perf_counter() - t0)


MAX_STOOD_TOP_DIFFERENCE_M = 0.015  # a stood-up model whose top is further from the query's is another pose


def stood_upright_if_same_height(model_to_query: np.ndarray, model_centre: np.ndarray, model_points: np.ndarray,
                                 query_points: np.ndarray) -> np.ndarray | None:
    """A strongly tilted registration stood upright (a yaw about +z through where it puts the model's
    centre, levelled on the query's top), when the model stands as high as the query does; else None.

    A bar or a bottle lying on the table fits its model rolled any way about its long axis, and the
    registration often rolls it 40-180 degrees, turning the crowd's grasps from above into grasps from
    the side or from below. When the model, upright, is as tall as the query, it shows the same rest
    pose and its grasps from above are the ones to try.
    """
    x_axis = model_to_query[:3, :3] @ np.array([1.0, 0.0, 0.0])
    if math.hypot(x_axis[0], x_axis[1]) < 0.5 or len(model_points) < 10 or len(query_points) < 10:
        return None  # the model's x axis stands up: no yaw to keep
    stood = upright_transform(model_to_query, model_centre, max_tilt=math.pi)
    placed = model_points @ stood[:3, :3].T + stood[:3, 3]
    heights = [np.percentile(points[:, 2], TOP_PERCENTILE) - np.percentile(points[:, 2], 100 - TOP_PERCENTILE)
               for points in (placed, query_points)]
    if abs(heights[0] - heights[1]) > MAX_STOOD_TOP_DIFFERENCE_M:
        return None
    return level_with_query(stood, model_points, query_points)


def register_rest(query: Any, index: Any, label: str, already: set[str]) -> list[Any]:
    """The query registered onto the recognised label's models that the recognition did not register.

    An object seen in three rest poses has (about) a model per pose; the recognition registers the
    shortlist, which may hold only the model of another pose, whose grasps then come from the side or
    from below. Registering the label's other models (a handful) finds the one in the query's pose.
    """
    from worker.perception.preprocess import prepare
    from worker.perception.recognition import score_candidate

    prepared: dict[float, Any] = {}
    out = []
    for indexed in index.models:
        if indexed.model.label != label or indexed.model.model_id in already:
            continue
        voxel = indexed.prepared.voxel
        if voxel not in prepared:
            prepared[voxel] = prepare(query, voxel)
        out.append(score_candidate(prepared[voxel], indexed, 0.5))
    return out


MAX_UPRIGHT_TILT = math.radians(30)


def registration_tilt(model_to_query: np.ndarray) -> float:
    """Radians between the model's up (+z) and the query's, as the registration turns it."""
    up = model_to_query[:3, :3] @ np.array([0.0, 0.0, 1.0])
    return math.acos(float(np.clip(up[2], -1.0, 1.0)))


def upright_transform(model_to_query: np.ndarray, model_centre: np.ndarray, max_tilt: float = MAX_UPRIGHT_TILT) -> np.ndarray:
    """The registration with its tilt taken out, when it is small: a turn about +z through where it puts
    the model's centre.

    Grasp-record models are built upright, one rest pose each, and the query lies on the same table,
    so a model matched in its own rest pose differs from the query by a yaw and a shift only; the
    six-degree-of-freedom registration adds a few degrees of tilt on round objects (any tilt fits a
    sphere), which would tip a top-down grasp off a small fruit. A large tilt means the model shows
    another rest pose and the registration's rotation is kept as it is.
    """
    rotation = model_to_query[:3, :3]
    up = rotation @ np.array([0.0, 0.0, 1.0])
    if math.acos(float(np.clip(up[2], -1.0, 1.0))) > max_tilt:
        return model_to_query
    x_axis = rotation @ np.array([1.0, 0.0, 0.0])
    yaw = math.atan2(x_axis[1], x_axis[0])  # the model's x axis, projected onto the table
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    centre = model_to_query[:3, :3] @ model_centre + model_to_query[:3, 3]
    out[:3, 3] = centre - out[:3, :3] @ model_centre
    return out


TOP_PERCENTILE = 97.0  # the top of a noisy view: a few points of Kinect noise stand above it
MAX_LEVELLING_M = 0.03  # a larger difference means the model shows another face: left as registered


def level_with_query(model_to_query: np.ndarray, model_points: np.ndarray, query_points: np.ndarray,
                     max_tilt: float = math.radians(1.0)) -> np.ndarray:
    """An upright registration raised or lowered so the model's top meets the query segment's top.

    The head Kinect sees both from above: the top of the object is in the crowd's views and in the
    query, whatever else is hidden. The registration's error is mostly vertical on small round or flat
    objects (a centimetre on the plum and the soap), and a pinch a centimetre low on a fruit squeezes it
    out upwards; the crowd's grasp keeps its depth below the top. Tilted registrations (another rest
    pose) are left as they are.
    """
    up = model_to_query[:3, :3] @ np.array([0.0, 0.0, 1.0])
    if math.acos(float(np.clip(up[2], -1.0, 1.0))) > max_tilt or len(model_points) < 10 or len(query_points) < 10:
        return model_to_query
    placed = model_points @ model_to_query[:3, :3].T + model_to_query[:3, 3]
    shift = float(np.percentile(query_points[:, 2], TOP_PERCENTILE) - np.percentile(placed[:, 2], TOP_PERCENTILE))
    if abs(shift) > MAX_LEVELLING_M:
        return model_to_query
    out = model_to_query.copy()
    out[2, 3] += shift
    return out


def record_outcome(settings: Any, model_id: int, grasp_id: str, success: bool) -> None:
    from backend.core.db import session_scope
    from backend.services.object_models import record_grasp_outcome

    with session_scope(settings.sqlalchemy_url) as db:
        record_grasp_outcome(db, model_id, grasp_id, success)


def record_pose(settings: Any, grasp_id: str) -> np.ndarray | None:
    """The gripper pose a grasp record holds, in its own base_link (the raw-record baseline's grasp)."""
    from backend.core.db import session_scope
    from backend.models import Grasp
    from worker.tasks import pose_of

    if not grasp_id.isdigit():
        return None
    with session_scope(settings.sqlalchemy_url) as db:
        row = db.get(Grasp, int(grasp_id))
        return pose_of(row) if row is not None else None


# --- the trials -------------------------------------------------------------------------------------------

METHODS = ("recognised", "centroid_top_down", "raw_record")


def clear_of_table(pose: np.ndarray) -> bool:
    """The fingers stay above the table at the grasp and on the approach to it."""
    pregrasp_z = pose[2, 3] - PREGRASP_BACKOFF_M * pose[2, 0]
    return min(pose[2, 3], pregrasp_z) >= TABLE_Z_IN_BASE + FINGER_CLEARANCE_M


def approach_tilt(pose: np.ndarray) -> float:
    """Radians between the tool's approach axis (its x) and straight down."""
    return float(np.arccos(np.clip(-pose[2, 0], -1.0, 1.0)))


def execution_order(grasps: list[dict[str, Any]]) -> list[int]:
    """Indices of a recognition's grasps in the order to try them: best success rate first, then more
    attempts (the ranking the statistics give); among grasps the statistics cannot tell apart, the
    approach nearest vertical first (a grasp taken from above needs the least of the registration)."""
    def key(index: int) -> tuple[float, int, float]:
        grasp = grasps[index]
        attempts = int(grasp.get("attempts") or 0)
        rate = int(grasp.get("successes") or 0) / attempts if attempts else 0.0
        return (-rate, -attempts, approach_tilt(np.asarray(grasp["pose"])))
    return sorted(range(len(grasps)), key=key)


FOOTPRINT_MARGIN_M = 0.02  # a grasp's tool frame this far outside the query's footprint is for something else


def over_footprint(pose: np.ndarray, points: np.ndarray, margin: float = FOOTPRINT_MARGIN_M) -> bool:
    """Whether the tool frame lies over the query segment's horizontal extent (give or take ``margin``)."""
    low, high = points[:, :2].min(axis=0) - margin, points[:, :2].max(axis=0) + margin
    return bool(np.all(pose[:2, 3] >= low) and np.all(pose[:2, 3] <= high))


def reachable_grasps(rig: SimRig, grasps: list[np.ndarray], limit: int = 24, over: np.ndarray | None = None
                     ) -> Iterator[tuple[int, str, np.ndarray]]:
    """Those of ``grasps`` (best first) the fingers can reach without the table in the way, and whose
    pre-grasp and grasp poses the arm on that side can reach: (its index, the side, the pose), lazily
    (the IK runs from wherever the arm is when the next one is asked for). With ``over`` (the query's
    points), only grasps over them: a registration that failed puts its grasps 20-60 cm off the object."""
    for number, pose in enumerate(grasps[:limit]):
        pose = raised_clear_of_table(pose)
        if not clear_of_table(pose) or (over is not None and not over_footprint(pose, over)):
            continue
        side = side_for(float(pose[1, 3]))
        pregrasp = pose.copy()
        pregrasp[:3, 3] -= PREGRASP_BACKOFF_M * pose[:3, 0]
        if rig.reachable(side, pregrasp) and rig.reachable(side, pose):
            yield number, side, pose


def best_reachable(rig: SimRig, grasps: list[np.ndarray], limit: int = 24) -> tuple[int, str, np.ndarray] | None:
    """The first of :func:`reachable_grasps`, or None."""
    return next(reachable_grasps(rig, grasps, limit), None)


def raised_clear_of_table(pose: np.ndarray, max_tilt: float = MAX_UPRIGHT_TILT) -> np.ndarray:
    """A grasp from above whose fingers would touch the table, raised until they clear it.

    The crowd closes the fingers on a flat object barely above the table (1.5 cm for the soap); the
    registration's few millimetres of error can put that pose into the table, where the arm would
    push instead of grasp. Raised, it pinches the same place a little higher. Grasps from the side
    are left as they are (and refused by ``clear_of_table`` when too low).
    """
    if approach_tilt(pose) > max_tilt or pose[2, 3] >= TABLE_Z_IN_BASE + FINGER_CLEARANCE_M:
        return pose
    raised = pose.copy()
    raised[2, 3] = TABLE_Z_IN_BASE + FINGER_CLEARANCE_M
    return raised


MAX_CENTRING_SHIFT_M = 0.03  # a larger correction means the points are not the grasped part


def centred_on_segment(pose: np.ndarray, points: np.ndarray, min_points: int = 20) -> np.ndarray:
    """The grasp shifted along its closing direction (tool y) to centre the fingers on the query's points
    between them: the registration's centimetre is what drops an 8 cm apple from 9 cm open fingers.

    Only the points the pads would sweep as they close count (within the pads' width of the tool frame,
    inside the open gap, no further down than a centimetre past the pads' tips; at any height above:
    the head Kinect sees a tall object's top, 4-5 cm above the pads, better than its sides); a shift
    over 3 cm, or too few points, leaves the grasp as it is.
    """
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    between = ((local[:, 0] <= PAD_TIP_PAST_TOOL_M + 0.01) & (np.abs(local[:, 2]) <= PAD_HALF_WIDTH_M)
               & (np.abs(local[:, 1]) <= GRIPPER_MAX_GAP / 2))
    if int(between.sum()) < min_points:
        return pose
    shift = float((local[between, 1].min() + local[between, 1].max()) / 2)
    if abs(shift) > MAX_CENTRING_SHIFT_M:
        return pose
    centred = pose.copy()
    centred[:3, 3] += shift * pose[:3, 1]
    return centred


MAX_LENGTHWISE_SHIFT_M = 0.05  # a larger correction means the points are not the grasped part


def centred_lengthwise(pose: np.ndarray, points: np.ndarray, min_points: int = 20) -> np.ndarray:
    """A grasp from above shifted along the pads' faces (tool z, horizontal) to the middle of the query's
    points between the open fingers.

    The crowd pinches an object at its middle; the registration slides along a bar or a round fruit by
    a centimetre or two, and pads a centimetre off a fruit's centre (they are 2.4 cm wide) touch it on a
    flank, or a bar off its centre of mass tips in the fingers. A shift over 5 cm, too few points, or a
    grasp from the side leaves the grasp as it is.
    """
    if approach_tilt(pose) > MAX_UPRIGHT_TILT:
        return pose
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    between = np.abs(local[:, 1]) <= GRIPPER_MAX_GAP / 2
    if int(between.sum()) < min_points:
        return pose
    low, high = np.percentile(local[between, 2], [2.0, 98.0])
    shift = float((low + high) / 2)
    if abs(shift) > MAX_LENGTHWISE_SHIFT_M:
        return pose
    centred = pose.copy()
    centred[:3, 3] += shift * pose[:3, 2]
    return centred


def centred(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """A returned grasp centred on the query segment: along the pads first, then between the fingers."""
    return centred_on_segment(centred_lengthwise(pose, points), points)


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


def centroid_grasp(centroid: np.ndarray) -> np.ndarray:
    """The baseline: straight down at the segment's centroid, fingers across the robot's y axis (yaw 0)."""
    z = max(float(centroid[2]), TABLE_Z_IN_BASE + FINGER_CLEARANCE_M + 0.005)
    return pose_from(np.array([centroid[0], centroid[1], z]), top_down(0.0))


@dataclass
class TrialResult:
    label: str
    placement: Placement
    recognised_as: str
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    fed_back: bool = False  # the recognised grasp's outcome went into its model's statistics
    pose_has_records: bool | None = None  # whether the crowd's records hold a view of this rest pose


def run_trial(rig: SimRig, settings: Any, placement: Placement, feedback: bool = True) -> TrialResult:
    """One placement: capture, segment, recognise; then each method's grasp from the same placement."""
    rig.place(placement)
    capture = rig.capture()
    near = np.array([TABLE_CENTRE[0], TABLE_CENTRE[1], TABLE_Z_IN_BASE])
    segmentation = segment_nearest_object(capture.points, capture.colours, near, np.random.default_rng(0),
                                          max_distance=1.0)
    result = TrialResult(rig.name, placement, "no segment")
    if segmentation is None:
        for method in METHODS:
            result.outcomes[method] = Outcome(False, "no object segmented on the table")
        return result
    recognised = recognise(settings, segmentation.points, segmentation.colours)
    result.recognised_as = recognised.label
    ordered = [group[i] for group in recognised.grasp_groups for i in execution_order(group)]
    recognised_grasps = reachable_grasps(rig, [centred(np.asarray(g["pose"]), segmentation.points) for g in ordered],
                                         over=segmentation.points)
    candidates: dict[str, tuple[int, str, np.ndarray] | None] = {"recognised": next(recognised_grasps, None)}
    candidates["centroid_top_down"] = best_reachable(rig, [centroid_grasp(segmentation.centroid)])
    raw = record_pose(settings, str(ordered[0]["grasp_id"])) if ordered else None
    candidates["raw_record"] = best_reachable(rig, [raw]) if raw is not None else None
    touched = False  # the object lies as placed until a method has tried it
    for method in METHODS:
        chosen = candidates[method]
        if chosen is None:
            why = "no grasp returned" if method != "centroid_top_down" and not recognised.grasps else "no reachable grasp"
            result.outcomes[method] = Outcome(False, why if recognised.model_id is not None or method == "centroid_top_down"
                                              else f"recognised as {recognised.label}")
            continue
        number, side, pose = chosen
        if touched:
            rig.place(placement)  # every method starts from the same placement
        outcome = rig.execute(side, pose)
        approaches = 1
        while method == "recognised" and outcome.reason == APPROACH_FAILED and approaches < MAX_APPROACHES:
            following = next(recognised_grasps, None)
            if following is None:
                break
            number, side, pose = following
            outcome = rig.execute(side, pose)
            approaches += 1
        touched = True
        result.outcomes[method] = outcome
        log.debug("%s, %s grasp: %s, lifted %.3f m; against the truth before the grasp: %s", rig.name, method,
                  outcome.reason, outcome.lifted_m, {k: round(v, 4) for k, v in outcome.truth.items()})
        if method == "recognised" and feedback and recognised.model_id is not None and outcome.reason != APPROACH_FAILED:
            record_outcome(settings, int(ordered[number]["model_id"]), str(ordered[number]["grasp_id"]), outcome.success)
            result.fed_back = True
    return result


@dataclass(frozen=True)
class GraspEvalConfig:
    objects: int = 6
    trials: int = 8  # placements per object (N = 48 over the six); every method tries each
    seed: int = 0
    crowd_picks: int = 9  # the scripted participant's attempts per object, its rest poses in turn
    objects_dir: Path | None = None
    feedback: bool = True


def choose_objects(config: GraspEvalConfig, objects_dir: Path) -> list[Path]:
    """The first ``objects`` of DEFAULT_OBJECTS that the objects folder has (a fixed, documented set)."""
    available = [objects_dir / name for name in DEFAULT_OBJECTS if (objects_dir / name / "collision.obj").is_file()]
    if not available:
        raise FileNotFoundError(f"{objects_dir}: none of the evaluation's objects ({', '.join(DEFAULT_OBJECTS)})")
    if config.objects > len(available):
        raise ValueError(f"--objects {config.objects}: only {len(available)} of the evaluation's objects are in {objects_dir}")
    return available[:config.objects]


@contextmanager
def rig_for(object_dir: Path, seed: int) -> Iterator[SimRig]:
    rig = SimRig(object_dir, seed)
    try:
        yield rig
    finally:
        rig.close()


def rate(successes: int, trials: int) -> float | None:
    return successes / trials if trials else None


def evaluate_grasping(config: GraspEvalConfig, data_dir: Path | None = None, reuse: bool = False) -> dict[str, Any]:
    """The whole evaluation; returns the report (the ``--json`` document).

    With ``data_dir`` the database, blobs, crowd dataset and the crowd's counts (``crowd.json``) stay
    there; with ``reuse`` too, the trials alone run against what an earlier run kept there (its models
    with the outcomes fed back so far), on the placements that run drew for the same seed.
    """
    from backend.core.config import Settings

    t0 = time.perf_counter()
    objects_dir = config.objects_dir or default_objects_dir()
    chosen = choose_objects(config, objects_dir)
    rng = np.random.default_rng(config.seed)
    with tempfile.TemporaryDirectory(prefix="crowdgrasp-grasp-eval-") as scratch:
        root = data_dir or Path(scratch)
        settings = Settings(data_dir=root / "data")
        if reuse:
            crowd, build = kept_crowd(root, chosen)
            for counts in crowd.values():  # the draws the crowd's placements took in that run
                for _ in range(int(counts["attempts"])):
                    random_placement(rng)
            crowd_seconds = 0.0
        else:
            crowd, build, crowd_seconds = crowd_and_build(chosen, config, rng, settings, root)
        trials = run_trials(chosen, settings, config, rng, crowd)
    return report(trials, crowd, build, config, seconds=time.perf_counter() - t0, crowd_seconds=crowd_seconds)


def crowd_and_build(chosen: list[Path], config: GraspEvalConfig, rng: np.random.Generator, settings: Any, root: Path
                    ) -> tuple[dict[str, dict[str, Any]], dict[str, Any], float]:
    """The scripted crowd's picks of every object, imported and built into models: (the crowd's counts
    per object, the build's result, the crowd's seconds)."""
    t0 = time.perf_counter()
    records: list[CrowdRecord] = []
    crowd: dict[str, dict[str, Any]] = {}
    for number, object_dir in enumerate(chosen):
        with rig_for(object_dir, config.seed + number) as rig:
            picked, attempts = crowd_picks(rig, config.crowd_picks, rng)
            poses = rig.rest_poses
        records.extend(picked)
        crowd[object_dir.name] = {"attempts": attempts, "records": len(picked),
                                  "records_per_rest_pose": [sum(r.rest == pose for r in picked) for pose in range(poses)]}
        log.info("crowd: %s picked %d of %d times (per rest pose: %s)", object_dir.name, len(picked), attempts,
                 crowd[object_dir.name]["records_per_rest_pose"])
    crowd_seconds = time.perf_counter() - t0
    if not records:
        raise RuntimeError("the scripted crowd picked none of the objects: no grasp records to build models from")
    build = store_and_build(records, settings, root / "crowd-dataset")
    (root / "crowd.json").write_text(json.dumps({"crowd": crowd, "models": build.get("models")}))
    return crowd, build, crowd_seconds


def kept_crowd(root: Path, chosen: list[Path]) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """The crowd's counts and the build's model count an earlier run kept in ``root``."""
    path = root / "crowd.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no kept run to reuse (run with --keep {root} first)")
    kept = json.loads(path.read_text())
    missing = [d.name for d in chosen if d.name not in kept["crowd"]]
    if missing:
        raise ValueError(f"the run kept in {root} has no crowd records of {', '.join(missing)}")
    return {d.name: kept["crowd"][d.name] for d in chosen}, {"models": kept.get("models")}


def run_trials(chosen: list[Path], settings: Any, config: GraspEvalConfig, rng: np.random.Generator,
               crowd: dict[str, dict[str, Any]]) -> list[TrialResult]:
    """``config.trials`` placements of every object the crowd picked, each tried by every method."""
    trials: list[TrialResult] = []
    for number, object_dir in enumerate(chosen):
        counts = crowd[object_dir.name]
        if not counts["records"]:
            continue  # no records, no model: the target is over the objects the crowd managed to pick
        with rig_for(object_dir, config.seed + 100 + number) as rig:
            for _ in range(config.trials):
                drawn = random_placement(rng)
                placement = replace(drawn, rest=drawn.rest % rig.rest_poses)
                trial = run_trial(rig, settings, placement, config.feedback)
                per_pose = counts.get("records_per_rest_pose")
                trial.pose_has_records = bool(per_pose[placement.rest]) if per_pose else None
                log.info("trial %s in rest pose %d (as %s): %s", trial.label, placement.rest, trial.recognised_as,
                         {m: o.reason for m, o in trial.outcomes.items()})
                trials.append(trial)
    return trials


def report(trials: list[TrialResult], crowd: dict[str, dict[str, Any]], build: dict[str, Any], config: GraspEvalConfig,
           seconds: float, crowd_seconds: float) -> dict[str, Any]:
    """The contract's keys (success_rate, per_object, baselines, trials) and what explains them.

    ``success_rate`` is over every trial of the objects the crowd picked; ``by_rest_pose_coverage``
    splits the same trials by whether the crowd's records hold a view of the rest pose each lay in.
    """
    def successes(method: str, subset: list[TrialResult]) -> int:
        return sum(t.outcomes[method].success for t in subset)

    def summary(subset: list[TrialResult]) -> dict[str, Any]:
        return {"trials": len(subset), "successes": successes("recognised", subset),
                "success_rate": rate(successes("recognised", subset), len(subset)),
                "baselines": {m: rate(successes(m, subset), len(subset)) for m in METHODS[1:]}}

    per_object = {}
    for label in sorted({t.label for t in trials}):
        of_label = [t for t in trials if t.label == label]
        per_object[label] = {"trials": len(of_label), "successes": successes("recognised", of_label),
                             "recognised": sum(t.recognised_as == label for t in of_label),
                             "baselines": {m: successes(m, of_label) for m in METHODS[1:]},
                             "failures": failure_counts(of_label, "recognised"),
                             "trials_in_poses_with_records": sum(t.pose_has_records is True for t in of_label),
                             "successes_in_poses_with_records": successes("recognised", [t for t in of_label if t.pose_has_records])}
    failures = {method: failure_counts(trials, method) for method in METHODS}
    return {
        "success_rate": rate(successes("recognised", trials), len(trials)),
        "per_object": per_object,
        "baselines": {m: rate(successes(m, trials), len(trials)) for m in METHODS[1:]},
        "trials": len(trials),
        "recognition_accuracy": rate(sum(t.recognised_as == t.label for t in trials), len(trials)),
        "by_rest_pose_coverage": {"poses_with_records": summary([t for t in trials if t.pose_has_records]),
                                  "poses_without_records": summary([t for t in trials if t.pose_has_records is False])},
        "crowd": crowd,
        "objects_not_picked_by_crowd": sorted(label for label, c in crowd.items() if not c["records"]),
        "models": build.get("models"),
        "outcomes_fed_back": sum(t.fed_back for t in trials),
        "failures": failures,
        "settings": {"objects": config.objects, "trials_per_object": config.trials, "seed": config.seed,
                     "crowd_picks": config.crowd_picks, "feedback": config.feedback},
        "seconds": round(seconds, 1),
        "crowd_seconds": round(crowd_seconds, 1),
    }


def failure_counts(trials: list[TrialResult], method: str) -> dict[str, int]:
    """Why ``method`` failed, over ``trials``: recognition ("recognised as ..."), reach ("no reachable
    grasp", "pre-grasp not reached"), collision ("grasp pose not reached (blocked)"), slip ("dropped",
    "not lifted", "lifted, not between the fingers")."""
    reasons: dict[str, int] = {}
    for trial in trials:
        outcome = trial.outcomes.get(method)
        if outcome is not None and not outcome.success:
            reasons[outcome.reason] = reasons.get(outcome.reason, 0) + 1
    return reasons


def format_table(result: dict[str, Any]) -> list[str]:
    """The success table: per object, then overall, with both baselines beside."""
    lines = [f"{'object':<20} {'trials':>6} {'recognised':>10} {'grasped':>8} {'centroid':>9} {'raw record':>10}"]
    for label, row in result["per_object"].items():
        lines.append(f"{label:<20} {row['trials']:>6} {row['recognised']:>10} {row['successes']:>8} "
                     f"{row['baselines']['centroid_top_down']:>9} {row['baselines']['raw_record']:>10}")

    def pct(value: float | None) -> str:
        return "-" if value is None else f"{100 * value:.0f}%"

    lines.append(f"{'overall':<20} {result['trials']:>6} {pct(result['recognition_accuracy']):>10} "
                 f"{pct(result['success_rate']):>8} {pct(result['baselines']['centroid_top_down']):>9} "
                 f"{pct(result['baselines']['raw_record']):>10}")
    coverage = result["by_rest_pose_coverage"]
    if coverage["poses_without_records"]["trials"]:
        lines.append(f"in rest poses the crowd's records show: {coverage['poses_with_records']['trials']} trials, "
                     f"{pct(coverage['poses_with_records']['success_rate'])}; in poses they do not: "
                     f"{coverage['poses_without_records']['trials']} trials, {pct(coverage['poses_without_records']['success_rate'])}")
    if result["objects_not_picked_by_crowd"]:
        lines.append(f"not picked by the crowd (no model, not in the rate): {', '.join(result['objects_not_picked_by_crowd'])}")
    return lines


@click.command("grasp-eval")
@click.option("--objects", type=click.IntRange(1, len(DEFAULT_OBJECTS)), default=GraspEvalConfig.objects, show_default=True,
              help="How many objects (the first of a fixed list of objects the PR2's gripper fits).")
@click.option("--trials", type=click.IntRange(1), default=GraspEvalConfig.trials, show_default=True,
              help="Placements per object; the recognised grasp and both baselines each try every one.")
@click.option("--seed", type=int, default=GraspEvalConfig.seed, show_default=True, help="Seeds the placements.")
@click.option("--crowd-picks", type=click.IntRange(1), default=GraspEvalConfig.crowd_picks, show_default=True,
              help="The scripted participant's picks per object (their records build the models).")
@click.option("--no-feedback", is_flag=True, help="Do not feed executed grasps' outcomes back into the ranking.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the report here as JSON.")
@click.option("--keep", "keep_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Keep the evaluation's database, blobs and crowd dataset in this folder (default: a temporary one).")
@click.option("--reuse", is_flag=True,
              help="With --keep: skip the crowd and the build, run the trials against the models kept there.")
def grasp_eval_command(objects: int, trials: int, seed: int, crowd_picks: int, no_feedback: bool, json_out: Path | None,
                       keep_dir: Path | None, reuse: bool) -> None:
    """Recognise, then grasp: the simulated PR2 picks objects up with the crowd's grasps (and two baselines)."""
    config = GraspEvalConfig(objects=objects, trials=trials, seed=seed, crowd_picks=crowd_picks, feedback=not no_feedback)
    if reuse and keep_dir is None:
        raise click.UsageError("--reuse needs --keep DIR (the folder an earlier run kept)")
    try:
        result = evaluate_grasping(config, keep_dir.resolve() if keep_dir else None, reuse)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        raise click.ClickException(str(exc)) from exc
    for line in format_table(result):
        click.echo(line)
    click.echo(f"({result['trials']} trials, {result['seconds']:.0f} s)", err=True)
    if json_out is not None:
        json_out.write_text(json.dumps(result, indent=2))


def main() -> None:
    """``python -m worker.grasp_eval`` (the ``make bench`` entry): the default run, its table printed."""
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    grasp_eval_command.main(standalone_mode=True)


if __name__ == "__main__":
    main()
