"""Test harness: ``crowdgrasp sim --ros2`` as its own process, and a bridge with the PR2 profile in front of it."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from bridge_helpers import wait_for

from tests.conftest import stop_process

VENV_BIN = Path(sys.executable).parent


def start_sim(domain_id: int, spool_dir: Path, log_path: Path, seed: int = 5) -> subprocess.Popen:  # type: ignore[type-arg]
    """The simulated PR2 on DDS, in a process of its own (small, slow camera feeds: 2 shared cores)."""
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(domain_id)}
    command = [str(VENV_BIN / "crowdgrasp"), "sim", "--ros2", "--domain-id", str(domain_id), "--seed", str(seed),
               "--spool-dir", str(spool_dir), "--camera-size", "160x120", "--camera-fps", "5"]
    with log_path.open("ab") as log:
        return subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)


def kill_sim(process: subprocess.Popen) -> None:  # type: ignore[type-arg]
    """As a crash would: no goodbye on the graph."""
    process.kill()
    process.wait(timeout=10)


def stop_sim(process: subprocess.Popen) -> None:  # type: ignore[type-arg]
    if process.poll() is None:
        stop_process(process)


def top_down_goal(x: float, y: float, z: float, frame: str = "base_link") -> dict[str, Any]:
    """A geometry_msgs/PoseStamped with the gripper pointing down (pitch 90 degrees), as the UI sends it."""
    half = np.sqrt(0.5)
    return {"header": {"frame_id": frame, "stamp": {"secs": int(time.time()), "nsecs": 0}},
            "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": half, "z": 0.0, "w": half}}}


def wait_until(predicate: Any, timeout: float, what: str) -> None:
    assert wait_for(predicate, timeout=timeout, interval=0.05), f"timed out after {timeout:.0f} s: {what}"
