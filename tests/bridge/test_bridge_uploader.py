"""Spooling and posting grasp records against a fake backend that enforces the contract."""

from __future__ import annotations

import asyncio
import json
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from bridge_fake_backend import TOKEN, FakeBackend

from robot_bridge.pcd import read_pcd, write_pcd
from robot_bridge.uploader import GraspUploader

pytestmark = pytest.mark.timeout(60)


def metadata(**overrides: object) -> dict[str, object]:
    base: dict[str, object] = {
        "captured_at": "2026-01-01T00:00:00.000+00:00", "raw_label": None, "sensor_frame": "head_mount_kinect_rgb_optical_frame",
        "camera_pose": {"position": [0, 0, 1], "orientation": [0, 0, 0, 1]},
        "gripper_pose": {"frame": "base_link", "position": [0.5, 0, 0.6], "orientation": [0, 0.7, 0, 0.7]},
        "finger_forces": {"left": [[0.0, 10.0]], "right": [[0.0, 9.0]]}, "success": True, "lift_height": 0.06,
        "placement_section": None, "placement_hit": None, "arm": "left",
    }
    base.update(overrides)
    return base


def cloud() -> bytes:
    rng = np.random.default_rng(0)
    return write_pcd(rng.uniform(-0.05, 0.05, (100, 3)), rng.integers(0, 255, (100, 3), dtype=np.uint8))


@pytest.fixture()
def backend() -> Iterator[FakeBackend]:
    server = FakeBackend()
    yield server
    server.close()


async def _until(predicate, timeout: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    deadline = asyncio.get_running_loop().time() + timeout
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            raise TimeoutError("condition not met")
        await asyncio.sleep(0.02)


def test_pcd_round_trip() -> None:
    points = np.array([[0.1, 0.2, 0.3], [1.0, -1.0, 0.5]])
    colours = np.array([[255, 0, 10], [1, 2, 3]], dtype=np.uint8)
    back_points, back_colours = read_pcd(write_pcd(points, colours))
    assert np.allclose(back_points, points, atol=1e-6) and (back_colours == colours).all()


def test_posts_once_labels_and_patches_placement(backend: FakeBackend, tmp_path: Path) -> None:
    async def scenario() -> None:
        uploader = GraspUploader(tmp_path, backend.url, TOKEN, retry_initial_s=0.05)
        uploader.start()
        key = uploader.capture(metadata(), cloud())
        await asyncio.sleep(0.2)
        assert backend.records == {}  # not labelled yet: not ready
        uploader.update(key, raw_label="red apple", ready=True)
        await _until(lambda: len(backend.records) == 1)
        assert uploader.pending() == [key]  # kept until placement is known
        uploader.update(key, placement_section=3, placement_hit=True, closed=True)
        await _until(lambda: uploader.pending() == [])
        await uploader.stop()

    asyncio.run(scenario())
    record = backend.records[1]
    assert record["metadata"]["raw_label"] == "red apple"
    assert record["metadata"]["placement_section"] == 3 and record["metadata"]["placement_hit"] is True
    assert [r[0] for r in backend.requests] == ["POST", "PATCH"]
    assert read_pcd(record["cloud"])[0].shape == (100, 3)


def test_survives_an_outage_and_a_lost_answer_without_duplicates(backend: FakeBackend, tmp_path: Path) -> None:
    backend.fail_next = 3
    backend.lose_next_answer = 1

    async def scenario() -> None:
        uploader = GraspUploader(tmp_path, backend.url, TOKEN, retry_initial_s=0.05, retry_max_s=0.2)
        uploader.start()
        key = uploader.capture(metadata(raw_label="mug", placement_section=2, placement_hit=False), cloud())
        uploader.update(key, ready=True, closed=True)
        await _until(lambda: uploader.pending() == [])
        await uploader.stop()

    asyncio.run(scenario())
    assert len(backend.records) == 1
    statuses = [status for _, _, status in backend.requests]
    assert statuses == [503, 503, 503, -1, 200]


def test_backend_down_keeps_records_across_restart(tmp_path: Path) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        dead_port = probe.getsockname()[1]

    async def first_run() -> str:
        uploader = GraspUploader(tmp_path, f"http://127.0.0.1:{dead_port}", TOKEN, retry_initial_s=0.05, timeout_s=1)
        uploader.start()
        key = uploader.capture(metadata(raw_label="fork"), cloud())
        uploader.update(key, ready=True)  # not closed: the bridge stops before placement
        await asyncio.sleep(0.5)
        await uploader.stop()
        return key

    key = asyncio.run(first_run())
    stored = json.loads((tmp_path / "records" / f"{key}.json").read_text())
    assert stored["backend_id"] is None
    backend = FakeBackend()
    try:
        async def second_run() -> None:
            uploader = GraspUploader(tmp_path, backend.url, TOKEN, retry_initial_s=0.05)
            uploader.start()
            await _until(lambda: uploader.pending() == [])
            await uploader.stop()

        asyncio.run(second_run())
        assert [r["key"] for r in backend.records.values()] == [key]
    finally:
        backend.close()


def test_rejected_records_are_set_aside(backend: FakeBackend, tmp_path: Path) -> None:
    async def scenario() -> None:
        uploader = GraspUploader(tmp_path, backend.url, "wrong-token", retry_initial_s=0.05)
        uploader.start()
        key = uploader.capture(metadata(), cloud())
        uploader.update(key, ready=True, closed=True)
        await _until(lambda: uploader.pending() == [])
        await uploader.stop()

    asyncio.run(scenario())
    assert backend.records == {}
    errors = list((tmp_path / "rejected").glob("*.error.json"))
    assert len(errors) == 1 and json.loads(errors[0].read_text())["status"] == 401


def test_a_placement_arriving_during_the_post_is_not_lost(backend: FakeBackend, tmp_path: Path) -> None:
    """The bridge may learn the placement while the POST is in flight: it must still reach the backend."""

    async def scenario() -> None:
        uploader = GraspUploader(tmp_path, backend.url, TOKEN, retry_initial_s=0.05)
        key = uploader.capture(metadata(raw_label="cup"), cloud())
        uploader.update(key, ready=True)
        original_post = uploader._post

        async def slow_post(http, record):  # type: ignore[no-untyped-def]
            result = await original_post(http, record)
            uploader.update(key, placement_section=5, placement_hit=False, closed=True)  # lands mid-delivery
            return result

        uploader._post = slow_post  # type: ignore[method-assign]
        uploader.start()
        await _until(lambda: uploader.pending() == [])
        await uploader.stop()

    asyncio.run(scenario())
    record = backend.records[1]
    assert record["metadata"]["placement_section"] == 5 and record["metadata"]["placement_hit"] is False


def test_a_late_label_goes_as_a_patch(backend: FakeBackend, tmp_path: Path) -> None:
    async def scenario() -> None:
        uploader = GraspUploader(tmp_path, backend.url, TOKEN, retry_initial_s=0.05)
        uploader.start()
        key = uploader.capture(metadata(placement_section=1, placement_hit=None), cloud())
        uploader.update(key, ready=True)  # posted without a label, still open
        await _until(lambda: len(backend.records) == 1)
        await _until(lambda: json.loads((tmp_path / "records" / f"{key}.json").read_text())["backend_id"] is not None)
        uploader.update(key, raw_label="stapler", closed=True)
        await _until(lambda: uploader.pending() == [])
        await uploader.stop()

    asyncio.run(scenario())
    assert backend.records[1]["metadata"]["raw_label"] == "stapler"
    assert [r[0] for r in backend.requests] == ["POST", "PATCH"]
