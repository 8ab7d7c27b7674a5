"""The bridge killed (SIGKILL) mid-session, while the backend is unreachable and a grasp the participant
has just labelled is only in the bridge's spool: a new bridge on the same spool delivers that grasp,
once, and the participant's client reconnects with a fresh grant from the backend and controls the
robot again. (The page's own reconnection through the UI: tests/e2e/test_teleop.py.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import roslibpy
from sqlalchemy import select

from backend.models import Grasp
from tests.backend.conftest import live_slot, make_world, register
from tests.e2e.conftest import ROOT, free_port
from tests.integration.test_bridge_to_backend import stack, wait_for  # noqa: F401 - the fixture
from worker.perception.io import read_cloud

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


def _line(process: subprocess.Popen[str], prefix: str, timeout_s: float) -> list[str]:
    """The next stdout line of ``process`` that starts with ``prefix``, split."""
    found: list[list[str]] = []

    def read() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            if line.startswith(prefix):
                found.append(line.split())
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout_s)
    assert found, f"no '{prefix}' from the bridge within {timeout_s:.0f} s"
    return found[0]


def _bridge_process(robot: dict, port: int, backend_url: str, spool: Path, log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "crowdgrasp.cli", "bridge", "--robot-id", str(robot["id"]), "--sim", "--host", "127.0.0.1",
         "--port", str(port), "--backend-url", backend_url, "--spool-dir", str(spool), "--seed", "3"],
        stdout=log.open("ab"), stderr=subprocess.STDOUT, cwd=ROOT,
        env={**os.environ, "CROWDGRASP_ROBOT_TOKEN": robot["token"], "CROWDGRASP_ROBOT_SECRET": robot["secret"]})


def _reconnect(port: int, auth: dict[str, Any]) -> roslibpy.Ros:
    """What the page's link does after a lost connection: a new socket, auth first, its subscriptions."""
    ros = roslibpy.Ros(host="127.0.0.1", port=port)
    ros.run(timeout=10)
    ros.send_on_ready(roslibpy.Message({"op": "auth", **auth}))
    states: list[dict] = []
    roslibpy.Topic(ros, "/joint_states", "sensor_msgs/JointState", throttle_rate=100).subscribe(states.append)
    assert wait_for(lambda: bool(states), timeout=15), "no joint states after reconnecting"
    return ros


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_killed_bridge_loses_no_acknowledged_grasp(stack, tmp_path: Path) -> None:  # noqa: ANN001, F811
    api, live, _ = stack
    w = make_world(api)
    participant = register(api)
    appointment = live_slot(api, w, participant, seconds_left=600)
    started = api.post(f"/appointments/{appointment}/begin", participant).json()
    port, spool = free_port(), tmp_path / "spool"
    config = {"robot_id": w.robot["id"], "secret": w.robot["secret"], "token": w.robot["token"], "port": port,
              "backend_url": live.url, "spool_dir": str(spool), "auth": started["auth"], "label": "orange"}
    first = subprocess.Popen([sys.executable, "-m", "tests.faults.bridge_session", json.dumps(config)], cwd=ROOT,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=(tmp_path / "first.log").open("wb"),
                             text=True)
    second: subprocess.Popen[bytes] | None = None
    ros: roslibpy.Ros | None = None
    try:
        _, grasp_key, points = _line(first, "captured", 90)
        live.stop()  # the backend is unreachable when the participant labels the grasp
        assert first.stdin is not None
        first.stdin.write("label\n")
        first.stdin.flush()
        _line(first, "labelled", 15)  # acknowledged to the participant
        assert (spool / "records" / f"{grasp_key}.json").exists()
        first.send_signal(signal.SIGKILL)
        first.wait()
        assert api.get("/grasps", w.researcher).json()["total"] == 0

        live.start()
        second = _bridge_process(w.robot, port, live.url, spool, tmp_path / "second.log")
        assert wait_for(lambda: api.get("/grasps", w.researcher).json()["total"] == 1, timeout=60), (
            (tmp_path / "second.log").read_text()[-3000:])
        assert wait_for(lambda: not list((spool / "records").glob("*.json")), timeout=10)

        # the participant's client comes back: a fresh grant for the same session opens the new bridge
        again = api.post(f"/appointments/{appointment}/begin", participant)
        assert again.status_code == 200 and again.json()["session_id"] == started["session_id"], again.text
        ros = _reconnect(port, again.json()["auth"])

        with api.session() as db:
            grasps = list(db.scalars(select(Grasp)))
        assert len(grasps) == 1, "the grasp was stored once"
        grasp = grasps[0]
        assert grasp.idempotency_key == grasp_key and grasp.raw_label == "orange"
        assert grasp.session_id == started["session_id"] and grasp.robot_id == w.robot["id"] and grasp.success
        assert grasp.cloud_points == int(points)
        cloud = read_cloud(api.get(f"/grasps/{grasp.id}/cloud.pcd", w.researcher).content)
        assert len(cloud) == int(points)
        assert not (spool / "rejected").exists()
        assert api.get(f"/sessions/{started['session_id']}", participant).json()["score"] >= api.settings.points_per_grasp
    finally:
        if ros is not None:
            ros.close()
        for process in (first, second):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait()
        time.sleep(0.2)
