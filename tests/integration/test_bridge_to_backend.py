"""The simulated PR2's bridge against the real backend: a participant's session begins over REST,
roslibpy authenticates with the MAC the backend issued, grasps, lifts and labels an object, and the
grasp record with its cloud lands in the backend's database. Also: a forged MAC, a session that has
ended, and a backend outage that loses nothing."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import roslibpy

from backend.main import create_app
from tests.backend.conftest import Api, _truncate, live_slot, make_settings, make_world, register
from tests.integration.live_backend import LiveBackend
from worker.perception.io import read_cloud

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridge"))
from bridge_helpers import LoopThread, pick_up_fruit, roslibpy_client, wait_for  # noqa: E402

from robot_bridge.app import Bridge  # noqa: E402
from robot_bridge.config import BridgeConfig  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture
def stack(database_url: str, tmp_path: Path) -> Iterator[tuple[Api, LiveBackend, Any]]:
    from fastapi.testclient import TestClient

    _truncate(database_url)
    settings = make_settings(database_url, tmp_path)
    app = create_app(settings, run_reaper=False)
    live = LiveBackend(app)
    live.start()
    with TestClient(app) as client:
        client.cookies.clear()
        yield Api(client, settings, app), live, None
    if live.server is not None and not live.server.should_exit:
        live.stop()


def _bridge(robot: dict, backend_url: str, spool: Path) -> tuple[LoopThread, Bridge]:
    loop = LoopThread()
    config = BridgeConfig(robot_id=str(robot["id"]), secret=robot["secret"], port=0, backend_url=backend_url,
                          robot_token=robot["token"], spool_dir=spool, seed=3, upload_retry_initial_s=0.2)
    bridge = Bridge(config)
    loop.run(bridge.start(), timeout=90)
    return loop, bridge


def _auth_op(fields: dict) -> dict:
    return {"op": "auth", **fields}


def _pick_up(bridge: Bridge, ros: roslibpy.Ros) -> dict:
    """Grasp and lift a fruit; returns the 'captured' grasp event."""
    return pick_up_fruit(bridge.world, ros).captured


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_grasp_reaches_the_backend_and_survives_an_outage(stack, tmp_path: Path) -> None:  # noqa: ANN001
    api, live, _ = stack
    w = make_world(api)
    w.robot["bridge_url"] = "unused"
    participant = register(api)
    appointment = live_slot(api, w, participant, seconds_left=600)
    started = api.post(f"/appointments/{appointment}/begin", participant).json()
    loop, bridge = _bridge(w.robot, live.url, tmp_path / "spool")
    try:
        # a forged MAC is refused before anything else happens
        forged = dict(started["auth"], mac="0" * 128)
        from websockets.sync.client import connect

        with connect(f"ws://127.0.0.1:{bridge.port}") as ws:
            ws.send(json.dumps(_auth_op(forged)))
            status = json.loads(ws.recv(timeout=5))
            assert status["op"] == "status" and status["level"] == "error"

        ros = roslibpy_client(bridge.port, _auth_op(started["auth"]), lambda: bridge.server.controller is not None)
        try:
            topics = ros.get_topics()
            assert "/joint_states" in topics and "/head_mount_kinect/rgb/image_raw/compressed" in topics
            captured = _pick_up(bridge, ros)
            # the backend goes away just as the participant labels the grasp: the record is spooled,
            # then delivered once, when the backend is back
            live.stop()
            label = roslibpy.Service(ros, "/crowdgrasp/label_grasp", "crowdgrasp/LabelGrasp")
            label.call(roslibpy.ServiceRequest({"label": "orange"}), timeout=5)
            time.sleep(1.0)
            assert bridge.uploader is not None and bridge.uploader.pending()
            assert api.get("/grasps", w.researcher).json()["total"] == 0
            live.start()
            assert wait_for(lambda: api.get("/grasps", w.researcher).json()["total"] == 1, timeout=30)
            time.sleep(1.5)  # the record stays spooled until its placement is known; it is not sent again
            assert api.get("/grasps", w.researcher).json()["total"] == 1

            grasp = api.get("/grasps", w.researcher).json()["items"][0]
            assert grasp["session_id"] == started["session_id"] and grasp["raw_label"] == "orange"
            assert grasp["gripper_pose"]["frame"] == "base_link" and len(grasp["finger_forces"]["left"]) > 10
            cloud = read_cloud(api.get(f"/grasps/{grasp['id']}/cloud.pcd", w.researcher).content)
            assert len(cloud) == grasp["cloud_points"] == captured["points"] and cloud.colors is not None
            assert api.get(f"/sessions/{started['session_id']}", participant).json()["score"] >= 10
            # the participant ends the session early: the backend tells the bridge (its held-open grant
            # watch), which takes control away, long before the MAC's end
            api.post(f"/sessions/{started['session_id']}/end", participant)
            assert wait_for(lambda: bridge.server.controller is None, timeout=10)
        finally:
            ros.close()

        # a session whose time is up: its (genuine) MAC no longer opens the robot
        short = api.post(f"/appointments/{live_slot(api, w, participant, seconds_left=2)}/begin", participant).json()
        time.sleep(2.5)
        with connect(f"ws://127.0.0.1:{bridge.port}") as ws:
            ws.send(json.dumps(_auth_op(short["auth"])))
            refused = json.loads(ws.recv(timeout=5))
            assert refused["op"] == "status" and refused["level"] == "error" and "end" in refused["msg"], refused
    finally:
        loop.run(bridge.stop(), timeout=30)
        loop.close()
