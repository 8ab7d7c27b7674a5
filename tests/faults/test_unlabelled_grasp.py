"""A participant places an object and never labels it: the recorder posts the record unlabelled after
the grace window, keeps it open for a late label, then closes it; the unlabelled records behind it in
the recorder's loop are posted as well (an undefined name in ``_post_overdue`` once stopped them all)."""

from __future__ import annotations

import asyncio
import logging
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import robot_bridge.recorder as recorder_module
from robot_bridge.pcd import write_pcd
from robot_bridge.recorder import ArmObservation, GraspRecorder, _OpenRecord
from robot_bridge.sim.scene import section_at
from robot_bridge.uploader import GraspUploader

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridge"))
from bridge_fake_backend import TOKEN, FakeBackend  # noqa: E402

pytestmark = pytest.mark.timeout(60)
DOWN = np.array([0.0, 0.7071068, 0.0, 0.7071068])


class IdleArm:
    """A robot whose one gripper stays open: the recorder only runs its overdue-label bookkeeping."""

    arms = ("l",)

    def observe(self) -> dict[str, ArmObservation]:
        return {"l": ArmObservation(time.time(), 0.09, 0.09, (0.0, 0.0), np.array([0.5, 0.0, 0.7]), DOWN)}

    async def capture(self) -> None:
        return None

    def set_highlight(self, section: int | None) -> None:
        return None


def _metadata(section: int) -> dict[str, Any]:
    pose = {"position": [0.5, 0.0, 0.6], "orientation": [0.0, 0.0, 0.0, 1.0]}
    return {"captured_at": "2026-12-15T10:00:00.000+00:00", "raw_label": None, "sensor_frame": "head_mount_kinect_rgb_optical_frame",
            "camera_pose": pose, "gripper_pose": {"frame": "base_link", **pose}, "finger_forces": {"left": [], "right": []},
            "success": True, "lift_height": 0.08, "placement_section": section, "placement_hit": None, "arm": "left"}


def _placed_unlabelled(uploader: GraspUploader, section: int, placed_at: float) -> _OpenRecord:
    """What the recorder holds after a grasp was captured and placed without a label."""
    rng = np.random.default_rng(section)
    cloud = write_pcd(rng.uniform(-0.03, 0.03, (600, 3)) + [0.5, 0.0, 0.52], np.full((600, 3), 120, np.uint8))
    key = uploader.capture(_metadata(section), cloud, key=str(uuid.uuid4()))
    uploader.update(key, placement_section=section, placement_hit=None, closed=True, ready=False)
    return _OpenRecord(key=key, arm="l", placed=True, placed_at=placed_at)


def test_placed_and_never_labelled_records_are_posted_then_closed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(recorder_module, "LABEL_GRACE_S", 0.3)
    monkeypatch.setattr(recorder_module, "LATE_LABEL_S", 1.5)
    backend = FakeBackend()
    caplog.set_level(logging.ERROR, logger="robot_bridge.recorder")

    async def scenario() -> tuple[list[str], dict[str, Any]]:
        uploader = GraspUploader(tmp_path, backend.url, TOKEN, retry_initial_s=0.05)
        uploader.start()
        recorder = GraspRecorder(IdleArm(), uploader, section_at, rate_hz=50, seed=1)
        now = time.time()
        # first in the loop: already past its grace window; behind it, two placed a moment ago
        first = _placed_unlabelled(uploader, 1, now - 0.5)
        second = _placed_unlabelled(uploader, 2, now)
        third = _placed_unlabelled(uploader, 3, now)
        keys = [first.key, second.key, third.key]
        recorder.records = {r.key: r for r in (first, second, third)}
        recorder.start()
        await _until(lambda: len(backend.records) == 3, 10)  # all three posted, unlabelled
        assert set(recorder.state()["awaiting_label"]) == set(keys)  # still open for a late label
        assert sorted(uploader.pending()) == sorted(keys)
        await recorder.label("coffee mug", grasp_id=second.key)  # one label arrives late: a PATCH
        await _until(lambda: uploader.pending() == [], 10)  # the other two close after the late window
        states = recorder.state()
        await recorder.stop()
        await uploader.stop()
        return keys, states

    try:
        keys, states = asyncio.run(scenario())
    finally:
        backend.close()
    assert not [r for r in caplog.records if "tick failed" in r.getMessage()]
    assert states["awaiting_label"] == [] and states["spooled"] == 0
    assert sorted(backend.by_key) == sorted(keys)  # each record once
    by_key = {backend.records[i]["key"]: backend.records[i]["metadata"] for i in backend.records}
    for key, section in zip(keys, (1, 2, 3)):
        assert by_key[key]["placement_section"] == section
    assert by_key[keys[0]]["raw_label"] is None and by_key[keys[2]]["raw_label"] is None
    assert by_key[keys[1]]["raw_label"] == "coffee mug"
    posts = [r for r in backend.requests if r[0] == "POST"]
    patches = [r for r in backend.requests if r[0] == "PATCH"]
    assert [status for *_, status in posts] == [201, 201, 201]
    assert len(patches) == 1 and patches[0][2] == 200
    assert list((tmp_path / "records").iterdir()) == []


async def _until(predicate: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met")
        await asyncio.sleep(0.02)
