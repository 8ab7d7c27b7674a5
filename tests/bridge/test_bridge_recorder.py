"""The grasp recorder's state machine, fed by a scripted robot (no simulator)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bridge_fake_backend import TOKEN, FakeBackend

import robot_bridge.recorder as recorder_module
from robot_bridge.recorder import ArmObservation, Capture, GraspRecorder
from robot_bridge.sim.scene import section_at
from robot_bridge.uploader import GraspUploader

pytestmark = pytest.mark.timeout(60)
DOWN = np.array([0.0, 0.7071068, 0.0, 0.7071068])  # tool x axis pointing down


class ScriptedRobot:
    """One arm whose gripper state and tool pose the test sets; the 'Kinect' sees a cube near the tool."""

    arms = ("l",)

    def __init__(self) -> None:
        self.gap, self.target, self.forces = 0.09, 0.09, (0.0, 0.0)
        self.tool = np.array([0.5, 0.3, 0.55])
        self.highlights: list[int | None] = []
        self.rng = np.random.default_rng(0)

    def observe(self) -> dict[str, ArmObservation]:
        return {"l": ArmObservation(time.time(), self.gap, self.target, self.forces, self.tool.copy(), DOWN)}

    async def capture(self) -> Capture:
        cube = self.rng.uniform(-0.025, 0.025, (2000, 3)) + self.tool  # the held (or just released) object
        if self.tool[2] < 0.56:
            cube[:, 2] = np.abs(cube[:, 2] - self.tool[2]) + 0.51  # resting on the table
        return self.view(cube)

    def view(self, *above_table: np.ndarray) -> Capture:
        """The Kinect's view of the table with these points on it, and the palm's pose for the self-filter."""
        table = np.column_stack([self.rng.uniform(0.37, 0.87, 30000), self.rng.uniform(-0.6, 0.6, 30000), np.full(30000, 0.499)])
        points = np.concatenate([table, *above_table])
        colours = np.full((len(points), 3), 200, np.uint8)
        palm = (self.tool + [0, 0, 0.18], DOWN)
        return Capture(points, colours, "head_mount_kinect_rgb_optical_frame", np.array([0, 0, 1.4]), np.array([0, 0, 0, 1.0]),
                       {"l_gripper_palm_link": palm}, time.time())

    def set_highlight(self, section: int | None) -> None:
        self.highlights.append(section)


async def _until(predicate: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met")
        await asyncio.sleep(0.02)


def test_grasp_lift_place_and_a_late_label(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(recorder_module, "LABEL_GRACE_S", 0.3)
    backend = FakeBackend()
    events: list[dict[str, Any]] = []
    robot = ScriptedRobot()

    async def scenario() -> None:
        uploader = GraspUploader(tmp_path, backend.url, TOKEN, retry_initial_s=0.05)
        uploader.start()
        recorder = GraspRecorder(robot, uploader, section_at, on_event=events.append, rate_hz=50, seed=4)
        recorder.start()
        robot.target, robot.gap, robot.forces = 0.0, 0.05, (12.0, 11.0)  # closed on something 5 cm wide
        await _until(lambda: any(e["type"] == "grasped" for e in events))
        robot.tool = robot.tool + [0, 0, 0.08]  # lifted clear
        await _until(lambda: any(e["type"] == "captured" for e in events))
        captured = next(e for e in events if e["type"] == "captured")
        assert captured["success"] and captured["points"] > 500
        robot.tool = np.array([0.5, 0.0, 0.55])  # carried to section 2 and let go, before any label
        robot.target, robot.gap, robot.forces = 0.09, 0.09, (0.0, 0.0)
        await _until(lambda: any(e["type"] == "placed" for e in events))
        await _until(lambda: len(backend.records) == 1)  # posted unlabelled after the grace period
        assert backend.records[1]["metadata"]["raw_label"] is None
        answer = await recorder.label("tennis ball")
        assert answer["highlighted_section"] == 0  # already placed: nothing to highlight
        await _until(lambda: backend.records[1]["metadata"]["raw_label"] == "tennis ball")
        await _until(lambda: uploader.pending() == [])
        await recorder.stop()
        await uploader.stop()

    try:
        asyncio.run(scenario())
    finally:
        backend.close()
    record = backend.records[1]["metadata"]
    assert record["placement_section"] == 2 and record["placement_hit"] is None and record["arm"] == "left"
    assert abs(record["lift_height"] - 0.08) < 0.01
    with pytest.raises(ValueError):
        asyncio.run(GraspRecorder(robot, GraspUploader(tmp_path / "x", None, None), section_at).label("nothing"))


class ArmOverTheObject(ScriptedRobot):
    """An object let go near the front edge of section 5; while the open hand stays over it, the 'Kinect'
    sees the forearm too, sloping from the object towards the robot, outside the self-filter's boxes."""

    resting = np.array([0.67, 0.0, 0.535])  # a 5 cm cube on the table (top 0.499), 5 cm inside section 5

    async def capture(self) -> Capture:
        held = self.gap < 0.08
        cube = self.rng.uniform(-0.025, 0.025, (2000, 3)) + (self.tool if held else self.resting)
        if not held and np.linalg.norm(self.tool - self.resting) < 0.08:  # the open hand is still there
            t = self.rng.uniform(0.0, 1.0, 3000)
            forearm = np.column_stack([0.643 - 0.25 * t, self.rng.uniform(-0.03, 0.03, 3000), 0.53 + 0.17 * t])
            return self.view(cube, forearm)
        return self.view(cube)


def test_a_placement_is_seen_once_the_hand_has_left_the_object(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The forearm over a just-released object would pull its centre into the section in front of it:
    the recorder waits for the hand to withdraw before it looks."""
    monkeypatch.setattr(recorder_module, "LABEL_GRACE_S", 0.3)
    backend = FakeBackend()
    events: list[dict[str, Any]] = []
    robot = ArmOverTheObject()

    async def scenario() -> None:
        uploader = GraspUploader(tmp_path, backend.url, TOKEN, retry_initial_s=0.05)
        uploader.start()
        recorder = GraspRecorder(robot, uploader, section_at, on_event=events.append, rate_hz=50, seed=4)
        recorder.start()
        robot.tool = robot.resting + [0, 0, 0.2]
        robot.target, robot.gap, robot.forces = 0.0, 0.05, (12.0, 11.0)
        await _until(lambda: any(e["type"] == "grasped" for e in events))
        robot.tool = robot.tool + [0, 0, 0.08]
        await _until(lambda: any(e["type"] == "captured" for e in events))
        robot.tool = robot.resting + [0, 0, 0.03]  # lowered onto its spot and let go
        robot.target, robot.gap, robot.forces = 0.09, 0.09, (0.0, 0.0)
        await asyncio.sleep(1.6)  # the participant lingers past the object's settling second
        assert not any(e["type"] == "placed" for e in events)
        robot.tool = robot.resting + [0, 0, 0.15]  # then lifts the hand away
        await _until(lambda: any(e["type"] == "placed" for e in events))
        await recorder.stop()
        await uploader.stop()

    try:
        asyncio.run(scenario())
    finally:
        backend.close()
    placed = next(e for e in events if e["type"] == "placed")
    assert placed["section"] == 5, placed
