"""Grasp capture, as on the real robot: from gripper state, forces, TF and the head Kinect only.

A grasp starts when a closing gripper stalls on something with force; when the gripper has risen
``lift_clear_m`` above where it closed, the Kinect view is segmented (table plane, clusters, the one
nearest the gripper) and a record is spooled. The participant's label (a service) makes it ready
to post and highlights a random table section; opening the gripper starts placement detection.
"""

from __future__ import annotations

import asyncio
import collections
import datetime
import logging
import random
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from robot_bridge.messages import pose_dict
from robot_bridge.pcd import write_pcd
from robot_bridge.perception import gripper_filter_boxes, segment_nearest_object
from robot_bridge.uploader import GraspUploader

log = logging.getLogger(__name__)

MIN_HOLD_GAP = 0.004  # m: a gripper closed further than this holds nothing
STALL_MARGIN = 0.003  # m: commanded gap this far below the actual one means the fingers are blocked
MIN_HOLD_FORCE = 0.5  # N summed over both pads, where force sensing exists
HOLD_CONFIRM_S = 0.3
FORCE_WINDOW_S = 10.0
LABEL_GRACE_S = 20.0  # a placed record waits this long for its label before it is posted without one
LATE_LABEL_S = 600.0  # after that, a label still arriving this long after placement goes as a PATCH
SETTLE_WINDOW_S = 0.3  # the lifted gripper must hold still this long ...
SETTLE_TOLERANCE_M = 0.004  # ... within this, before the Kinect capture
# Where a placed object lies is seen once the hand has left it: while the open fingers and forearm are
# still over it, their points join its cluster and pull its centre towards the robot, into the section
# in front of it.
WITHDRAWN_M = 0.08  # the tool this far from where it let go has left the object
WITHDRAW_WAIT_S = 5.0  # a hand that stays longer is self-filtered and the object seen with it
SETTLE_GIVE_UP_S = 3.0  # after placement, wait this long for a label before posting without one
ARM_NAMES = {"l": "left", "r": "right"}


@dataclass
class ArmObservation:
    stamp: float  # epoch seconds
    gap: float
    gap_target: float | None
    forces: tuple[float, float] | None  # left and right pad, N
    tool_position: np.ndarray  # base_link
    tool_orientation: np.ndarray


@dataclass
class Capture:
    """A whole head-camera view in base_link, with the robot's link poses for the self-filter."""

    points: np.ndarray
    colours: np.ndarray
    sensor_frame: str
    camera_position: np.ndarray
    camera_orientation: np.ndarray
    link_poses: dict[str, tuple[np.ndarray, np.ndarray]]
    stamp: float


class GraspSource(Protocol):
    """What a robot kind provides to the recorder."""

    arms: tuple[str, ...]

    def observe(self) -> dict[str, ArmObservation] | None: ...

    async def capture(self) -> Capture | None: ...

    def set_highlight(self, section: int | None) -> None: ...


@dataclass
class _ArmState:
    phase: str = "idle"  # idle -> closing -> grasped -> held -> idle
    since: float = 0.0
    close_z: float = 0.0
    record_key: str | None = None
    release_position: np.ndarray | None = None
    forces: collections.deque[tuple[float, float, float]] = field(default_factory=lambda: collections.deque(maxlen=2000))
    recent: collections.deque[tuple[float, np.ndarray]] = field(default_factory=lambda: collections.deque(maxlen=100))


@dataclass
class _OpenRecord:
    key: str
    arm: str
    labelled: bool = False
    placed: bool = False
    highlighted: int | None = None
    placed_at: float | None = None
    posted_unlabelled: bool = False


class GraspRecorder:
    def __init__(self, source: GraspSource, uploader: GraspUploader, locate_section: Callable[[float, float], int | None],
                 section_count: int = 6, lift_clear_m: float = 0.05, rate_hz: float = 25.0,
                 on_event: Callable[[dict[str, Any]], None] | None = None, seed: int | None = None) -> None:
        self.source = source
        self.uploader = uploader
        self.locate_section = locate_section
        self.section_count = section_count
        self.lift_clear_m = lift_clear_m
        self.period = 1.0 / rate_hz
        self.on_event = on_event or (lambda event: None)
        self.arms = {arm: _ArmState() for arm in source.arms}
        self.records: dict[str, _OpenRecord] = {}
        self.latest_key: str | None = None
        self.highlighted: int | None = None
        self.rng = random.Random(seed)
        self.np_rng = np.random.default_rng(seed)
        self._task: asyncio.Task[None] | None = None
        self._busy: set[asyncio.Task[None]] = set()

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="grasp-recorder")

    async def stop(self) -> None:
        for task in [self._task, *self._busy]:
            if task is not None:
                task.cancel()
        for task in [self._task, *self._busy]:
            if task is not None:
                try:
                    await task
                except (asyncio.CancelledError, Exception):  # noqa: BLE001 - shutting down
                    pass

    async def _run(self) -> None:
        while True:
            try:
                self._tick()
            except Exception:  # noqa: BLE001 - keep recording after one bad observation
                log.exception("grasp recorder tick failed")
            await asyncio.sleep(self.period)

    def _spawn(self, coroutine: Any) -> None:
        task = asyncio.get_running_loop().create_task(coroutine)
        self._busy.add(task)
        task.add_done_callback(self._busy.discard)

    @staticmethod
    def holding(observation: ArmObservation) -> bool:
        if observation.gap <= MIN_HOLD_GAP:
            return False
        if observation.gap_target is not None and observation.gap_target > observation.gap - STALL_MARGIN:
            return False
        return observation.forces is None or sum(observation.forces) >= MIN_HOLD_FORCE

    @staticmethod
    def _settled(state: _ArmState, now: float) -> bool:
        """Capture once the lifted gripper holds still (a sharper view), or after a few seconds anyway."""
        if not state.recent:
            return False
        if now - state.recent[0][0] > SETTLE_GIVE_UP_S:
            return True
        window = [position for t, position in state.recent if now - t <= SETTLE_WINDOW_S]
        if now - state.recent[0][0] < SETTLE_WINDOW_S or len(window) < 2:
            return False
        return float(np.ptp(np.asarray(window), axis=0).max()) < SETTLE_TOLERANCE_M

    def _tick(self) -> None:
        observations = self.source.observe()
        if observations is None:
            return
        now = time.time()
        for arm, observation in observations.items():
            state = self.arms[arm]
            if observation.forces is not None:
                state.forces.append((observation.stamp, observation.forces[0], observation.forces[1]))
            holding = self.holding(observation)
            z = float(observation.tool_position[2])
            if state.phase == "idle" and holding:
                state.phase, state.since = "closing", now
            elif state.phase == "closing":
                if not holding:
                    state.phase = "idle"
                elif now - state.since >= HOLD_CONFIRM_S:
                    state.phase, state.since, state.close_z = "grasped", now, z
                    self.on_event({"type": "grasped", "arm": ARM_NAMES[arm]})
            elif state.phase == "grasped":
                if not holding:
                    state.phase = "idle"
                    self.on_event({"type": "dropped", "arm": ARM_NAMES[arm]})
                elif z - state.close_z >= self.lift_clear_m:
                    state.recent.append((now, observation.tool_position.copy()))
                    if self._settled(state, now):
                        state.phase = "capturing"
                        self._spawn(self._capture(arm, observation, z - state.close_z))
                else:
                    state.recent.clear()
            elif state.phase == "held" and not holding:
                state.phase = "placing"
                state.release_position = observation.tool_position.copy()
                self._spawn(self._detect_placement(arm))
        self._post_overdue(now)

    async def _capture(self, arm: str, observation: ArmObservation, lift_height: float) -> None:
        state = self.arms[arm]
        try:
            capture = await self.source.capture()
            segmentation = None
            if capture is not None:
                robot, keep = gripper_filter_boxes(arm, observation.gap)
                segmentation = await asyncio.to_thread(
                    segment_nearest_object, capture.points, capture.colours, observation.tool_position, self.np_rng,
                    robot, keep, capture.link_poses)
            if segmentation is None or capture is None:
                log.warning("grasp on %s arm: no object cloud near the gripper", ARM_NAMES[arm])
                self.on_event({"type": "capture_failed", "arm": ARM_NAMES[arm]})
                state.phase = "held"
                return
            await asyncio.sleep(0.5)
            latest = (self.source.observe() or {}).get(arm)
            success = latest is not None and self.holding(latest)
            for old_key, open_record in list(self.records.items()):  # a new grasp closes older label windows
                if not open_record.labelled:
                    self.uploader.update(old_key, ready=True, closed=open_record.placed)
                    open_record.labelled = True
                if open_record.placed:
                    self.records.pop(old_key)
            since = state.since - HOLD_CONFIRM_S - 1.0  # from a second before the fingers closed
            forces = [(t, fl, fr) for t, fl, fr in state.forces if t >= since]
            metadata = {
                "captured_at": datetime.datetime.fromtimestamp(capture.stamp, datetime.UTC).isoformat(timespec="milliseconds"),
                "raw_label": None,
                "sensor_frame": capture.sensor_frame,
                "camera_pose": pose_dict(capture.camera_position, capture.camera_orientation),
                "gripper_pose": {"frame": "base_link", **pose_dict(observation.tool_position, observation.tool_orientation)},
                "finger_forces": {"left": [[round(t - capture.stamp, 3), round(fl, 3)] for t, fl, _ in forces],
                                  "right": [[round(t - capture.stamp, 3), round(fr, 3)] for t, _, fr in forces]},
                "success": bool(success),
                "lift_height": round(float(lift_height), 4),
                "placement_section": None,
                "placement_hit": None,
                "arm": ARM_NAMES[arm],
            }
            key = self.uploader.capture(metadata, write_pcd(segmentation.points, segmentation.colours), key=str(uuid.uuid4()))
            self.records[key] = _OpenRecord(key=key, arm=arm)
            self.latest_key = key
            state.record_key = key
            state.phase = "held" if success else "idle"
            self.on_event({"type": "captured", "arm": ARM_NAMES[arm], "grasp_id": key, "success": bool(success),
                           "points": int(len(segmentation.points))})
        except Exception:
            state.phase = "held"
            raise

    async def label(self, text: str, grasp_id: str | None = None) -> dict[str, Any]:
        """The participant's label for the latest (or the named) grasp; highlights where to put it."""
        key = grasp_id or self.latest_key
        record = self.records.get(key) if key else None
        if record is None:
            raise ValueError("no grasp to label: pick an object up first")
        key = record.key
        if record.labelled:
            raise ValueError(f"grasp {key} is already labelled")
        label = text.strip()
        if not label:
            raise ValueError("label must not be empty")
        record.labelled = True
        record.highlighted = self.rng.randint(1, self.section_count) if not record.placed else None
        if record.highlighted is not None:
            self.highlighted = record.highlighted
            self.source.set_highlight(record.highlighted)
        self.uploader.update(key, raw_label=label[:200], ready=True, closed=record.placed)
        if record.placed:
            self.records.pop(key, None)
        self.on_event({"type": "labelled", "grasp_id": key, "label": label, "highlighted_section": record.highlighted})
        return {"grasp_id": key, "highlighted_section": record.highlighted or 0}

    async def _detect_placement(self, arm: str) -> None:
        state = self.arms[arm]
        key, state.record_key = state.record_key, None
        try:
            await asyncio.sleep(1.0)  # let the object settle
            record = self.records.get(key) if key else None
            if record is None:
                return
            key = record.key
            await self._hand_withdrawn(arm)
            capture = await self.source.capture()
            section, centroid = None, None
            if capture is not None and state.release_position is not None:
                latest = (self.source.observe() or {}).get(arm)
                robot, keep = gripper_filter_boxes(arm, latest.gap if latest else 0.09)
                segmentation = await asyncio.to_thread(
                    segment_nearest_object, capture.points, capture.colours, state.release_position, self.np_rng,
                    robot, [], capture.link_poses, 0.6, 0.25)
                if segmentation is not None:
                    centroid = segmentation.centroid
                    section = self.locate_section(float(centroid[0]), float(centroid[1]))
                    log.info("placement of %s: %d points centred at (%.3f, %.3f), section %s; let go at (%.3f, %.3f)",
                             key, len(segmentation.points), centroid[0], centroid[1], section,
                             state.release_position[0], state.release_position[1])
            hit = None if record.highlighted is None else section == record.highlighted
            record.placed, record.placed_at = True, time.time()
            self.uploader.update(key, placement_section=section, placement_hit=hit, closed=True, ready=record.labelled)
            if record.highlighted is not None:
                self.highlighted = None
                self.source.set_highlight(None)
            self.on_event({"type": "placed", "grasp_id": key, "section": section, "hit": hit})
            if record.labelled:
                self.records.pop(key, None)
        finally:
            state.phase = "idle"

    async def _hand_withdrawn(self, arm: str) -> None:
        """Wait (at most ``WITHDRAW_WAIT_S``) until the arm's tool is ``WITHDRAWN_M`` from where it let go."""
        released = self.arms[arm].release_position
        deadline = time.monotonic() + WITHDRAW_WAIT_S
        while released is not None and time.monotonic() < deadline:
            latest = (self.source.observe() or {}).get(arm)
            if latest is None or float(np.linalg.norm(latest.tool_position - released)) >= WITHDRAWN_M:
                return
            await asyncio.sleep(0.1)

    def _post_overdue(self, now: float) -> None:
        """Post placed records whose label is late; a label arriving later still goes, as a PATCH."""
        for key, record in list(self.records.items()):
            if not record.placed or record.placed_at is None or record.labelled:
                continue
            waited = now - record.placed_at
            if not record.posted_unlabelled and waited > LABEL_GRACE_S:
                record.posted_unlabelled = True
                self.uploader.update(key, ready=True, closed=False)
            elif waited > LATE_LABEL_S:
                record.labelled = True
                self.uploader.update(key, ready=True, closed=True)
                self.records.pop(key)

    def state(self) -> dict[str, Any]:
        return {
            "arms": {ARM_NAMES[a]: s.phase for a, s in self.arms.items()},
            "latest_grasp": self.latest_key,
            "awaiting_label": [k for k, r in self.records.items() if not r.labelled],
            "highlighted_section": self.highlighted or 0,
            "spooled": len(self.uploader.pending()),
        }
