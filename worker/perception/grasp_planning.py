"""Grasp planning: a recognition's grasps made ready to execute in the query's frame.

A recognition carries the crowd's grasps from the winning model's frame into the query's by the
six-degree-of-freedom registration. That is not yet what a robot should execute: on a round fruit
the registration tilts a few degrees (any tilt fits a sphere), it sits a centimetre low on flat
objects, slides along bars, and rolls lying bars over so grasps from above come from below. The
planner corrects each grasp against the query's own points, in this order:

1. **upright** (:func:`upright_transform`): a registration tilted less than ``MAX_UPRIGHT_TILT`` is
   turned about the vertical only (models are built upright, one rest pose each, on the same table);
2. **levelled** (:func:`level_with_query`): raised or lowered so the model's top meets the query's;
3. **stood up** (:func:`stood_upright_if_same_height`): a strongly tilted model that, stood upright,
   is as tall as the query shows the query's rest pose: its grasps from above are tried too;
4. **centred** (:func:`centred_lengthwise`, :func:`centred_on_segment`): along the pads, then between
   the fingers, on the query's points;
5. **clear of the support plane** (:func:`raised_clear_of_table`, :func:`clear_of_table`): a grasp from
   above whose fingers would touch the table is raised; one whose fingers or pre-grasp stay in it is dropped;
6. **over the footprint** (:func:`over_footprint`): a grasp whose tool frame lies off the query's
   horizontal extent belongs to a failed registration and is dropped.

Grasps come out best first: the models registered in the query's rest pose first (the winner's
first among them), then stood-up ones, then other rest poses; within a model by success rate, then
attempts, then the approach nearest vertical (:func:`execution_order`).

Frames: "up" is the support plane's normal (from the tabletop segmentation or the caller), else the
query's +z (a robot's base frame, as grasp records are); without a support plane the corrections
that need its height (5) are skipped, and the answer says so. The tool frame is the PR2's (and
ROS's ``*_gripper_tool_frame``): x the approach axis, y the closing direction, z along the pads' faces.
Thresholds are named constants in metres; the gripper's are a :class:`Gripper`'s (the PR2's by default).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from .grasps import Grasp, pose_to_position_quaternion

if TYPE_CHECKING:
    from .recognition import ModelIndex, Recognition

log = logging.getLogger(__name__)

#: A registration tilted more than this from upright shows the model in another rest pose.
MAX_UPRIGHT_TILT = math.radians(30)
#: Levelling only corrects registrations this close to upright (after ``upright_transform``: exact).
MAX_LEVELLING_TILT = math.radians(1.0)
#: The top of a noisy view: a few points of Kinect noise stand above it.
TOP_PERCENTILE = 97.0
#: A larger top difference means the model shows another face: left as registered.
MAX_LEVELLING_M = 0.03
#: A stood-up model whose height differs more than this from the query's shows another rest pose.
MAX_STOOD_HEIGHT_DIFFERENCE_M = 0.015
#: Centring between the fingers moves a grasp at most this far (more: the points are another part).
MAX_CENTRING_SHIFT_M = 0.03
#: Centring along the pads moves a grasp at most this far.
MAX_LENGTHWISE_SHIFT_M = 0.05
#: A tool frame this far outside the query's footprint is a grasp of something else.
FOOTPRINT_MARGIN_M = 0.02
#: Centring needs at least this many query points between the fingers.
MIN_CENTRING_POINTS = 20
#: Fewer query or model points than this: no levelling or standing up (no top to measure).
MIN_LEVELLING_POINTS = 10


@dataclass(frozen=True)
class Gripper:
    """A parallel gripper's geometry, in its tool frame (defaults: the PR2's, robot_bridge/sim/pr2_urdf.py)."""

    #: fully open, between the pads
    max_opening_m: float = 0.09
    #: how far the pads' tips reach past the tool frame along the approach axis
    pad_tip_past_tool_m: float = 0.005
    #: the pads' half width across the closing direction (along tool z)
    pad_half_width_m: float = 0.012
    #: a tool frame this close above the support plane puts the finger tips into it
    finger_clearance_m: float = 0.012
    #: the pre-grasp: this far back along the approach axis
    pregrasp_backoff_m: float = 0.10


PR2_GRIPPER = Gripper()


@dataclass(frozen=True)
class SupportPlane:
    """The plane the object rests on: ``normal · p + offset = 0``, the normal pointing up (to the object)."""

    normal: np.ndarray
    offset: float

    @classmethod
    def at_height(cls, height: float) -> SupportPlane:
        """A horizontal table top at ``z = height`` in the cloud's frame (+z up)."""
        return cls(np.array([0.0, 0.0, 1.0]), -float(height))

    @classmethod
    def from_coefficients(cls, coefficients: np.ndarray | list[float], towards: np.ndarray | None = None) -> SupportPlane:
        """``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, normalised; the normal turned to face
        ``towards`` (the object's points) when given."""
        values = np.asarray(coefficients, dtype=np.float64)
        length = float(np.linalg.norm(values[:3]))
        if values.shape != (4,) or not np.all(np.isfinite(values)) or length < 1e-9:
            raise ValueError("a support plane is four finite numbers a b c d (a x + b y + c z + d = 0) with (a, b, c) not zero")
        values = values / length
        if towards is not None and len(towards) and float(np.mean(towards @ values[:3]) + values[3]) < 0:
            values = -values
        return cls(values[:3], float(values[3]))

    def to_dict(self) -> dict[str, Any]:
        return {"normal": [float(v) for v in self.normal], "offset": self.offset}


def parse_support_plane(text: str, towards: np.ndarray | None = None) -> SupportPlane:
    """The REST parameter: one number (a table height, +z up) or four (``a b c d``), spaces or commas."""
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError as exc:
        raise ValueError(f"support_plane: {text!r} is not numbers: give a table height or a b c d") from exc
    if len(values) == 1 and math.isfinite(values[0]):
        return SupportPlane.at_height(values[0])
    if len(values) == 4:
        return SupportPlane.from_coefficients(values, towards)
    raise ValueError(f"support_plane: {text!r}: give one number (a table height, +z up) or four (a b c d)")


def levelling_transform(plane: SupportPlane | None) -> np.ndarray:
    """A rotation (4×4) taking the plane's normal onto +z: the frame the corrections work in."""
    out = np.eye(4)
    if plane is None:
        return out
    n = plane.normal / np.linalg.norm(plane.normal)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    sin, cos = float(np.linalg.norm(axis)), float(n[2])
    if sin < 1e-12:
        out[:3, :3] = np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
        return out
    k = axis / sin
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    out[:3, :3] = np.eye(3) + sin * skew + (1 - cos) * skew @ skew  # Rodrigues
    return out


# --- the registration: upright, levelled, stood up -------------------------------------------------

def tilt_of(rotation: np.ndarray) -> float:
    """Radians between the model's up (+z) and the query's, as ``rotation`` turns it."""
    up = np.asarray(rotation)[:3, :3] @ np.array([0.0, 0.0, 1.0])
    return math.acos(float(np.clip(up[2], -1.0, 1.0)))


def upright_transform(model_to_query: np.ndarray, model_centre: np.ndarray, max_tilt: float = MAX_UPRIGHT_TILT) -> np.ndarray:
    """The registration with its tilt taken out, when it is small: a turn about +z through where it puts
    the model's centre.

    Grasp-record models are built upright, one rest pose each, and the query lies on the same table,
    so a model matched in its own rest pose differs from the query by a yaw and a shift only; the
    registration's few degrees of tilt on a round object would tip a top-down grasp off a small fruit.
    A large tilt means another rest pose: the rotation is kept as registered.
    """
    rotation = model_to_query[:3, :3]
    if tilt_of(rotation) > max_tilt:
        return model_to_query
    x_axis = rotation @ np.array([1.0, 0.0, 0.0])
    yaw = math.atan2(x_axis[1], x_axis[0])  # the model's x axis, projected onto the table
    out = np.eye(4)
    out[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    centre = rotation @ model_centre + model_to_query[:3, 3]
    out[:3, 3] = centre - out[:3, :3] @ model_centre
    return out


def level_with_query(model_to_query: np.ndarray, model_points: np.ndarray, query_points: np.ndarray,
                     max_tilt: float = MAX_LEVELLING_TILT) -> np.ndarray:
    """An upright registration raised or lowered so the model's top meets the query's top.

    A sensor above the table sees the object's top in the crowd's views and in the query, whatever
    else is hidden; the registration's error is mostly vertical on small round or flat objects (a
    centimetre), and a pinch a centimetre low on a fruit squeezes it out upwards. Tilted registrations
    and tops more than ``MAX_LEVELLING_M`` apart (another face) are left as they are.
    """
    if tilt_of(model_to_query) > max_tilt or min(len(model_points), len(query_points)) < MIN_LEVELLING_POINTS:
        return model_to_query
    placed = model_points @ model_to_query[:3, :3].T + model_to_query[:3, 3]
    shift = float(np.percentile(query_points[:, 2], TOP_PERCENTILE) - np.percentile(placed[:, 2], TOP_PERCENTILE))
    if abs(shift) > MAX_LEVELLING_M:
        return model_to_query
    out = model_to_query.copy()
    out[2, 3] += shift
    return out


def height_span(points: np.ndarray) -> float:
    """How tall a noisy cloud stands (robust percentiles, not its extreme points)."""
    return float(np.percentile(points[:, 2], TOP_PERCENTILE) - np.percentile(points[:, 2], 100 - TOP_PERCENTILE))


def stood_upright_if_same_height(model_to_query: np.ndarray, model_centre: np.ndarray, model_points: np.ndarray,
                                 query_points: np.ndarray) -> np.ndarray | None:
    """A strongly tilted registration stood upright (a yaw about +z through where it puts the model's
    centre, levelled on the query's top), when the model then stands as high as the query; else None.

    A bar or a bottle lying on the table fits its model rolled any way about its long axis, and the
    registration often rolls it 40-180 degrees, turning the crowd's grasps from above into grasps from
    the side or from below. Upright and as tall as the query, the model shows the query's rest pose.
    """
    x_axis = model_to_query[:3, :3] @ np.array([1.0, 0.0, 0.0])
    if math.hypot(x_axis[0], x_axis[1]) < 0.5 or min(len(model_points), len(query_points)) < MIN_LEVELLING_POINTS:
        return None  # the model's x axis stands up: no yaw to keep
    stood = upright_transform(model_to_query, model_centre, max_tilt=math.pi)
    placed = model_points @ stood[:3, :3].T + stood[:3, 3]
    if abs(height_span(placed) - height_span(query_points)) > MAX_STOOD_HEIGHT_DIFFERENCE_M:
        return None
    return level_with_query(stood, model_points, query_points)


# --- one grasp: centred, clear of the table, over the footprint ----------------------------------------

def approach_tilt(pose: np.ndarray) -> float:
    """Radians between the tool's approach axis (its x) and straight down."""
    return float(np.arccos(np.clip(-pose[2, 0], -1.0, 1.0)))


def centred_on_segment(pose: np.ndarray, points: np.ndarray, gripper: Gripper = PR2_GRIPPER,
                       min_points: int = MIN_CENTRING_POINTS) -> np.ndarray:
    """The grasp shifted along its closing direction (tool y) to centre the fingers on the query's points
    between them: a centimetre of registration error drops an 8 cm apple from 9 cm open fingers.

    Only the points the pads would sweep count (within the pads' width of the tool frame, inside the
    open gap, no further down than a centimetre past the pads' tips; at any height above: a sensor
    above sees a tall object's top better than its sides); a shift over ``MAX_CENTRING_SHIFT_M``, or
    too few points, leaves the grasp as it is.
    """
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    between = ((local[:, 0] <= gripper.pad_tip_past_tool_m + 0.01) & (np.abs(local[:, 2]) <= gripper.pad_half_width_m)
               & (np.abs(local[:, 1]) <= gripper.max_opening_m / 2))
    if int(between.sum()) < min_points:
        return pose
    shift = float((local[between, 1].min() + local[between, 1].max()) / 2)
    if abs(shift) > MAX_CENTRING_SHIFT_M:
        return pose
    out = pose.copy()
    out[:3, 3] += shift * pose[:3, 1]
    return out


def centred_lengthwise(pose: np.ndarray, points: np.ndarray, gripper: Gripper = PR2_GRIPPER,
                       min_points: int = MIN_CENTRING_POINTS) -> np.ndarray:
    """A grasp from above shifted along the pads' faces (tool z) to the middle of the query's points
    between the open fingers.

    The crowd pinches an object at its middle; the registration slides along a bar or a fruit by a
    centimetre or two, and pads off a fruit's centre touch its flank, or a bar off its centre of mass
    tips in the fingers. A shift over ``MAX_LENGTHWISE_SHIFT_M``, too few points, or a grasp from the
    side leaves the grasp as it is.
    """
    if approach_tilt(pose) > MAX_UPRIGHT_TILT:
        return pose
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    between = np.abs(local[:, 1]) <= gripper.max_opening_m / 2
    if int(between.sum()) < min_points:
        return pose
    low, high = np.percentile(local[between, 2], [2.0, 98.0])
    shift = float((low + high) / 2)
    if abs(shift) > MAX_LENGTHWISE_SHIFT_M:
        return pose
    out = pose.copy()
    out[:3, 3] += shift * pose[:3, 2]
    return out


def centred(pose: np.ndarray, points: np.ndarray, gripper: Gripper = PR2_GRIPPER) -> np.ndarray:
    """A grasp centred on the query's points: along the pads first, then between the fingers."""
    return centred_on_segment(centred_lengthwise(pose, points, gripper), points, gripper)


def pregrasp_of(pose: np.ndarray, gripper: Gripper = PR2_GRIPPER) -> np.ndarray:
    """Where the approach starts: ``pregrasp_backoff_m`` back along the tool's approach axis."""
    out = pose.copy()
    out[:3, 3] -= gripper.pregrasp_backoff_m * pose[:3, 0]
    return out


def clear_of_table(pose: np.ndarray, table_z: float, gripper: Gripper = PR2_GRIPPER) -> bool:
    """The fingers stay above the table (at ``table_z``) at the grasp and at its pre-grasp."""
    lowest = min(pose[2, 3], pregrasp_of(pose, gripper)[2, 3])
    return bool(lowest >= table_z + gripper.finger_clearance_m)


def raised_clear_of_table(pose: np.ndarray, table_z: float, gripper: Gripper = PR2_GRIPPER,
                          max_tilt: float = MAX_UPRIGHT_TILT) -> np.ndarray:
    """A grasp from above whose fingers would touch the table, raised until they clear it.

    The crowd closes the fingers on a flat object barely above the table (1.5 cm for a soap bar); a
    few millimetres of registration error put that pose into the table, where the arm would push
    instead of grasp. Grasps from the side are left as they are (and refused by :func:`clear_of_table`).
    """
    floor = table_z + gripper.finger_clearance_m
    if approach_tilt(pose) > max_tilt or pose[2, 3] >= floor:
        return pose
    out = pose.copy()
    out[2, 3] = floor
    return out


def over_footprint(pose: np.ndarray, points: np.ndarray, margin: float = FOOTPRINT_MARGIN_M) -> bool:
    """Whether the tool frame lies over the query's horizontal extent (give or take ``margin``)."""
    low, high = points[:, :2].min(axis=0) - margin, points[:, :2].max(axis=0) + margin
    return bool(np.all(pose[:2, 3] >= low) and np.all(pose[:2, 3] <= high))


def execution_order(grasps: list[Grasp]) -> list[int]:
    """Indices of ``grasps`` in the order to try them: best success rate, then more attempts; among
    grasps the statistics cannot tell apart, the approach nearest vertical (it needs the least of the
    registration)."""
    return sorted(range(len(grasps)), key=lambda i: (-grasps[i].success_rate, -grasps[i].attempts,
                                                     approach_tilt(grasps[i].pose)))


# --- the plan ---------------------------------------------------------------------------------------------

@dataclass
class Registered:
    """One model registered onto the query: model frame → query frame, and its registration error."""

    model_id: str
    label: str
    model_points: np.ndarray
    grasps: list[Grasp]
    model_to_query: np.ndarray
    s_err: float


@dataclass
class PlannedGrasp:
    """A grasp ready to execute (query frame), or one dropped, with what was done to it and why."""

    grasp: Grasp
    model_id: str
    rest_pose: dict[str, Any]
    corrections: list[str]
    kept: bool
    why: str
    gripper: Gripper = PR2_GRIPPER

    def to_dict(self) -> dict[str, Any]:
        """The REST answer's grasp (docs/api.md, "Recognition"): pose, pre-grasp, approach, opening, statistics."""
        pose = self.grasp.pose
        pregrasp = pregrasp_of(pose, self.gripper)
        position, quaternion = pose_to_position_quaternion(pose)
        pre_position, pre_quaternion = pose_to_position_quaternion(pregrasp)
        return {**self.grasp.to_dict(), "model_id": int(self.model_id) if self.model_id.isdigit() else self.model_id,
                "position": position, "quaternion_xyzw": quaternion,
                "pregrasp": {"position": pre_position, "quaternion_xyzw": pre_quaternion, "pose": pregrasp.tolist()},
                "approach": [float(v) for v in pose[:3, 0]], "closing": [float(v) for v in pose[:3, 1]],
                "opening_m": self.gripper.max_opening_m, "rest_pose": self.rest_pose, "corrections": self.corrections}

    def debug(self) -> dict[str, Any]:
        return {"grasp_id": self.grasp.grasp_id, "model_id": self.model_id, "kept": self.kept, "why": self.why,
                "corrections": self.corrections, "rest_pose": self.rest_pose}


@dataclass
class GraspPlan:
    grasps: list[PlannedGrasp]
    support_plane: SupportPlane | None
    skipped: list[str] = field(default_factory=list)

    @property
    def kept(self) -> list[PlannedGrasp]:
        return [g for g in self.grasps if g.kept]

    def debug(self) -> dict[str, Any]:
        up = ("the support plane's normal" if self.support_plane is not None
              else "+z of the cloud's frame (no support plane: a robot's base frame is assumed)")
        return {"support_plane": None if self.support_plane is None else self.support_plane.to_dict(), "up": up,
                "skipped_corrections": self.skipped, "grasps": [g.debug() for g in self.grasps]}


def _model_grasps(registered: Registered, to_query: np.ndarray, rest_pose: dict[str, Any], steps: list[str]) -> list[tuple[Grasp, dict, list[str]]]:
    carried = [g.transformed(to_query) for g in registered.grasps]
    return [(carried[i], rest_pose, list(steps)) for i in execution_order(carried)]


def registered_groups(registrations: list[Registered], query_points: np.ndarray) -> list[tuple[Grasp, str, dict, list[str]]]:
    """Every registered model's grasps in the query frame (the corrected registration's), best first:
    models in the query's rest pose, then stood-up ones, then other rest poses (each in registration order)."""
    in_pose: list[tuple[Grasp, str, dict, list[str]]] = []
    stood_up: list[tuple[Grasp, str, dict, list[str]]] = []
    other: list[tuple[Grasp, str, dict, list[str]]] = []
    for reg in registrations:
        centre = reg.model_points.mean(axis=0)
        upright = level_with_query(upright_transform(reg.model_to_query, centre), reg.model_points, query_points)
        tilt = math.degrees(tilt_of(reg.model_to_query))
        same_pose = tilt_of(upright) <= MAX_UPRIGHT_TILT
        steps = ["upright", "levelled"] if same_pose else []
        rest = {"model_id": reg.model_id, "registration_tilt_deg": round(tilt, 1), "as_query": same_pose, "stood_up": False}
        for grasp, rest_pose, done in _model_grasps(reg, upright, rest, steps):
            (in_pose if same_pose else other).append((grasp, reg.model_id, rest_pose, done))
        if not same_pose:
            stood = stood_upright_if_same_height(reg.model_to_query, centre, reg.model_points, query_points)
            if stood is not None:
                stood_rest = {**rest, "as_query": True, "stood_up": True}
                for grasp, rest_pose, done in _model_grasps(reg, stood, stood_rest, ["stood up", "levelled"]):
                    stood_up.append((grasp, reg.model_id, rest_pose, done))
    return in_pose + stood_up + other


def plan_one(grasp: Grasp, query_points: np.ndarray, table_z: float | None, gripper: Gripper = PR2_GRIPPER
             ) -> tuple[Grasp, list[str], bool, str]:
    """Centre one grasp on the query's points and check it against the support plane (at ``table_z``,
    None: unknown) and the footprint: (the grasp, the corrections applied, kept, why)."""
    done = []
    pose = grasp.pose
    steps = [("centred along the pads", lambda q: centred_lengthwise(q, query_points, gripper)),
             ("centred between the fingers", lambda q: centred_on_segment(q, query_points, gripper))]
    if table_z is not None:
        steps.append(("raised clear of the support plane", lambda q: raised_clear_of_table(q, table_z, gripper)))
    for name, correct in steps:
        corrected = correct(pose)
        if not np.array_equal(corrected, pose):
            done.append(name)
        pose = corrected
    planned = replace(grasp, pose=pose)
    if table_z is not None and not clear_of_table(pose, table_z, gripper):
        return planned, done, False, "the fingers or the pre-grasp would be in the support plane"
    if not over_footprint(pose, query_points):
        return planned, done, False, "off the query's footprint (a failed registration's grasp)"
    return planned, done, True, "kept"


def plan_grasps(query_points: np.ndarray, registrations: list[Registered], support_plane: SupportPlane | None = None,
                gripper: Gripper = PR2_GRIPPER) -> GraspPlan:
    """Every registered model's grasps corrected against the query (module docstring), best first."""
    level = levelling_transform(support_plane)
    back = np.linalg.inv(level)
    points = query_points @ level[:3, :3].T
    table_z = None if support_plane is None else -support_plane.offset  # the plane's height once levelled
    skipped = [] if support_plane is not None else [
        "raised clear of the support plane", "dropped when in the support plane"]
    levelled = [Registered(r.model_id, r.label, r.model_points, r.grasps, level @ r.model_to_query, r.s_err)
                for r in registrations]
    planned = []
    for grasp, model_id, rest_pose, steps in registered_groups(levelled, points):
        corrected, done, kept, why = plan_one(grasp, points, table_z, gripper)
        in_query = corrected.transformed(back)
        planned.append(PlannedGrasp(in_query, model_id, rest_pose, steps + done, kept, why, gripper))
    return GraspPlan(planned, support_plane, skipped)


def registrations_for(query: Any, index: ModelIndex, recognition: Recognition, support_plane: SupportPlane | None = None,
                      alpha: float = 0.5) -> list[Registered]:
    """The recognised label's registered models, best first: the winner, the other candidates of its
    label, and, when none of them is registered upright (within ``MAX_UPRIGHT_TILT`` of the support
    plane's normal), the label's models the recognition did not register: an object seen in three
    rest poses has a model per pose, and the shortlist may hold only another pose's. Each more
    registration costs as much as the recognition's own, so it is done only then; a rolled bar that
    could be stood up still gets them, since a model registered upright beats a stood-up one.
    ``query`` is the query :class:`~.cloud.Cloud`."""
    from .preprocess import prepare
    from .recognition import score_candidate

    if recognition.model_id is None or recognition.transformation is None:
        return []
    models = {m.model.model_id: m.model for m in index.models}
    winner = models[recognition.model_id]
    out = [Registered(winner.model_id, winner.label, winner.cloud.points, winner.grasps, recognition.transformation,
                      recognition.candidates[0].s_err if recognition.candidates else 0.0)]
    others = sorted((c for c in recognition.candidates if c.label == recognition.label and c.model_id != recognition.model_id
                     and c.model_id in models), key=lambda c: c.s_err)
    out += [Registered(c.model_id, c.label, models[c.model_id].cloud.points, models[c.model_id].grasps,
                       np.linalg.inv(c.transformation), c.s_err) for c in others]
    level = levelling_transform(support_plane)
    if any(tilt_of(level @ r.model_to_query) <= MAX_UPRIGHT_TILT for r in out):
        return out
    registered = {c.model_id for c in recognition.candidates}
    prepared: dict[float, Any] = {}
    rest = []
    for indexed in index.models:
        if indexed.model.label != recognition.label or indexed.model.model_id in registered:
            continue
        voxel = indexed.prepared.voxel
        if voxel not in prepared:
            prepared[voxel] = prepare(query, voxel)
        c = score_candidate(prepared[voxel], indexed, alpha)
        rest.append(Registered(c.model_id, c.label, indexed.model.cloud.points, indexed.model.grasps,
                               np.linalg.inv(c.transformation), c.s_err))
    log.debug("registered %d more models of %s for their rest poses", len(rest), recognition.label)
    return out[:1] + sorted(out[1:] + rest, key=lambda r: r.s_err)  # the winner, then by registration error
