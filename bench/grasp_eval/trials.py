"""The trials: each placement captured, segmented, recognised through the REST API, then grasped.

A trial lays one object in a new pose (one of its rest poses, yaw anywhere, anywhere in the spawn
area of the table), captures the head Kinect cloud with the arms tucked, segments the tabletop as the
bridge does, sends the segment to ``POST /api/v1/recognitions`` (with the table's height as the
support plane) and executes the first grasp of the answer the arm's IK reaches, as a robot engineer
would: the grasps come planned, best first, from the platform; the robot's own part is reachability
and execution. A trial succeeds when the object is lifted 10 cm and still held 2 s later; the
outcome goes back through ``POST /models/{id}/grasp-outcomes`` with the robot's token.

Two baselines run on the very same placements: a top-down grasp at the segment's centroid, and the
best grasp's record pose as the record holds it (its own frame, no model transform).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.grasp_eval.config import GraspEvalConfig
from bench.grasp_eval.crowd import random_placement
from bench.grasp_eval.platform import Platform, Recognition
from bench.grasp_eval.rig import (
    APPROACH_FAILED,
    FINGER_CLEARANCE_M,
    MAX_APPROACHES,
    PREGRASP_BACKOFF_M,
    TABLE_Z_IN_BASE,
    Outcome,
    Placement,
    SimRig,
    pose_from,
    rig_for,
    side_for,
    top_down,
)
from robot_bridge.perception import segment_nearest_object
from robot_bridge.sim.scene import TABLE_CENTRE

log = logging.getLogger(__name__)

METHODS = ("recognised", "centroid_top_down", "raw_record")
#: at most this many of an answer's grasps are tried for reach (the IK costs)
MAX_GRASPS_TRIED = 24


def pregrasp_for(pose: np.ndarray) -> np.ndarray:
    pregrasp = pose.copy()
    pregrasp[:3, 3] -= PREGRASP_BACKOFF_M * pose[:3, 0]
    return pregrasp


def reachable_grasps(rig: SimRig, grasps: list[tuple[np.ndarray, np.ndarray]], limit: int = MAX_GRASPS_TRIED
                     ) -> Iterator[tuple[int, str, np.ndarray]]:
    """Those of ``grasps`` ((grasp, pre-grasp) poses, best first) whose pre-grasp and grasp the arm on that
    side reaches: (its index, the side, the pose), lazily (the IK runs from wherever the arm is when the
    next one is asked for)."""
    for number, (pose, pregrasp) in enumerate(grasps[:limit]):
        side = side_for(float(pose[1, 3]))
        if rig.reachable(side, pregrasp) and rig.reachable(side, pose):
            yield number, side, pose


def best_reachable(rig: SimRig, grasps: list[np.ndarray]) -> tuple[int, str, np.ndarray] | None:
    """The first of ``grasps`` the arm reaches (pre-grasp 10 cm back), or None."""
    return next(reachable_grasps(rig, [(g, pregrasp_for(g)) for g in grasps]), None)


def returned_poses(recognition: Recognition) -> list[tuple[np.ndarray, np.ndarray]]:
    """The answer's grasps as (grasp, pre-grasp) 4×4 poses, in the answer's order."""
    out = []
    for grasp in recognition.grasps:
        pose = np.asarray(grasp["pose"], dtype=np.float64)
        pregrasp = grasp.get("pregrasp") or {}
        out.append((pose, np.asarray(pregrasp["pose"], dtype=np.float64) if "pose" in pregrasp else pregrasp_for(pose)))
    return out


def centroid_grasp(centroid: np.ndarray) -> np.ndarray:
    """The baseline: straight down at the segment's centroid, fingers across the robot's y axis (yaw 0)."""
    z = max(float(centroid[2]), TABLE_Z_IN_BASE + FINGER_CLEARANCE_M + 0.005)
    return pose_from(np.array([centroid[0], centroid[1], z]), top_down(0.0))


def first_grasp_id(recognition: Recognition) -> str | None:
    """The best grasp's id (the raw-record baseline's record): the first returned, else the first considered."""
    considered = recognition.grasps or list((recognition.answer.get("grasp_planning") or {}).get("grasps") or [])
    return str(considered[0]["grasp_id"]) if considered and considered[0].get("grasp_id") is not None else None


@dataclass
class TrialResult:
    label: str
    placement: Placement
    recognised_as: str
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    fed_back: bool = False  # the recognised grasp's outcome went into its model's statistics
    pose_has_records: bool | None = None  # whether the crowd's records hold a view of this rest pose
    #: the recognition's worker time, its planning's share, and the HTTP round trip (ms)
    timing: dict[str, float] = field(default_factory=dict)


def timing_of(recognition: Recognition) -> dict[str, float]:
    planning = recognition.answer.get("grasp_planning") or {}
    worker_ms = float(recognition.answer.get("ms") or 0.0)
    planning_ms = float(planning.get("ms") or 0.0)
    return {"worker_ms": worker_ms, "planning_ms": planning_ms, "without_planning_ms": worker_ms - planning_ms,
            "round_trip_ms": recognition.round_trip_ms}


def run_trial(rig: SimRig, platform: Platform, placement: Placement, feedback: bool = True) -> TrialResult:
    """One placement: capture, segment, recognise over HTTP; then each method's grasp from the same placement."""
    rig.place(placement)
    capture = rig.capture()
    near = np.array([TABLE_CENTRE[0], TABLE_CENTRE[1], TABLE_Z_IN_BASE])
    segmentation = segment_nearest_object(capture.points, capture.colours, near, np.random.default_rng(0), max_distance=1.0)
    result = TrialResult(rig.name, placement, "no segment")
    if segmentation is None:
        for method in METHODS:
            result.outcomes[method] = Outcome(False, "no object segmented on the table")
        return result
    recognised = platform.recognise(segmentation.points, segmentation.colours, support_plane=TABLE_Z_IN_BASE)
    result.recognised_as, result.timing = recognised.label, timing_of(recognised)
    returned = recognised.grasps
    recognised_grasps = reachable_grasps(rig, returned_poses(recognised))
    candidates: dict[str, tuple[int, str, np.ndarray] | None] = {"recognised": next(recognised_grasps, None)}
    candidates["centroid_top_down"] = best_reachable(rig, [centroid_grasp(segmentation.centroid)])
    grasp_id = first_grasp_id(recognised)
    raw = platform.record_pose(grasp_id) if grasp_id is not None else None
    candidates["raw_record"] = best_reachable(rig, [raw]) if raw is not None else None
    touched = False  # the object lies as placed until a method has tried it
    for method in METHODS:
        chosen = candidates[method]
        if chosen is None:
            why = "no grasp returned" if method != "centroid_top_down" and not returned else "no reachable grasp"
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
            executed = returned[number]
            platform.record_outcome(int(executed["model_id"]), str(executed["grasp_id"]), outcome.success)
            result.fed_back = True
    return result


def run_trials(chosen: list[Path], platform: Platform, config: GraspEvalConfig, rng: np.random.Generator,
               crowd: dict[str, dict[str, Any]]) -> list[TrialResult]:
    """``config.trials`` placements of every object the crowd picked, each tried by every method."""
    trials: list[TrialResult] = []
    for number, object_dir in enumerate(chosen):
        counts = crowd.get(object_dir.name, {})
        if not counts.get("records", 1):
            continue  # no records, no model: the target is over the objects the crowd managed to pick
        with rig_for(object_dir, config.seed + 100 + number) as rig:
            for _ in range(config.trials):
                drawn = random_placement(rng)
                placement = replace(drawn, rest=drawn.rest % rig.rest_poses)
                trial = run_trial(rig, platform, placement, config.feedback)
                per_pose = counts.get("records_per_rest_pose")
                trial.pose_has_records = bool(per_pose[placement.rest]) if per_pose else None
                log.info("trial %s in rest pose %d (as %s): %s", trial.label, placement.rest, trial.recognised_as,
                         {m: o.reason for m, o in trial.outcomes.items()})
                trials.append(trial)
    return trials
