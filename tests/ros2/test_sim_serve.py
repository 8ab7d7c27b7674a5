"""``crowdgrasp serve --ros2``: the sim and the bridge as child processes on one ROS 2 domain, all stopped by SIGTERM."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import psutil
import pytest

from tests.conftest import kill_leftovers, stop_process
from tests.e2e.conftest import ROOT, free_port
from tests.ros2.conftest import DOMAIN_ID, Probe

pytest.importorskip("rclpy")
pytestmark = pytest.mark.timeout(120)


def _wait_web(server: subprocess.Popen[bytes], url: str, log: Path) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise AssertionError(f"crowdgrasp serve exited early: {log.read_text()[-3000:]}")
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=5).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise AssertionError(f"crowdgrasp serve did not come up in 60 s: {log.read_text()[-3000:]}")


def _command(process: psutil.Process) -> str:
    try:
        return " ".join(process.cmdline())
    except psutil.ZombieProcess:  # a child that exited already (its error is in serve's log)
        return f"(exited) {process.name()}"


@pytest.mark.slow
def test_serve_ros2_runs_sim_and_bridge_on_one_domain_and_stops_both(tmp_path: Path,
                                                                    rclpy_node: Probe) -> None:
    from sensor_msgs.msg import JointState

    port, bridge_port = free_port(), free_port()
    log = tmp_path / "serve.log"
    data = tmp_path / "data"
    with log.open("wb") as sink:
        server = subprocess.Popen(
            [sys.executable, "-m", "crowdgrasp.cli", "serve", "--ros2", "--domain-id", str(DOMAIN_ID), "--seed", "7", "--no-worker",
             "--port", str(port), "--bridge-port", str(bridge_port), "--data-dir", str(data)],
            stdout=sink, stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ))
    children: list[psutil.Process] = []
    try:
        _wait_web(server, f"http://127.0.0.1:{port}", log)
        children = psutil.Process(server.pid).children(recursive=True)
        commands = [_command(child) for child in children]
        # one seed for both: the sim lays its table from it, the bridge's recorder picks sections from it
        assert any(f" sim --ros2 --domain-id {DOMAIN_ID} --seed 7 " in c for c in commands), commands
        assert any(" bridge " in c and f"--ros2 --domain-id {DOMAIN_ID} --seed 7 " in c for c in commands), commands
        assert not any(" bridge " in c and "--sim" in c for c in commands), commands
        states: list[JointState] = []
        rclpy_node.node.create_subscription(JointState, "/joint_states", states.append, 10)
        deadline = time.monotonic() + 45
        while not states and time.monotonic() < deadline:
            time.sleep(0.1)
        assert states, f"no /joint_states on domain {DOMAIN_ID}: {log.read_text()[-3000:]}"

        assert stop_process(server, timeout=40), "serve still ran 40 s after SIGTERM"
        _, alive = psutil.wait_procs(children, timeout=5)
        assert alive == [], [(p.pid, _command(p)) for p in alive]
        assert (data / "sim-ros2" / "table-state.json").exists(), "the sim stopped cleanly, saving its table"
    finally:
        stop_process(server, timeout=5)  # only if the test failed before it stopped
        kill_leftovers(children)


def test_serve_seed_needs_a_simulated_robot() -> None:
    from click.testing import CliRunner

    from backend.cli import serve

    result = CliRunner().invoke(serve, ["--seed", "3", "--no-bridge"])
    assert result.exit_code == 2 and "--seed seeds the simulated PR2, which --no-bridge does not start" in result.output


@pytest.mark.slow
def test_serve_passes_its_seed_to_the_in_process_sim(tmp_path: Path) -> None:
    """Without --ros2 the seed goes to ``bridge --sim``: its table and its highlighted sections."""
    port, bridge_port = free_port(), free_port()
    log = tmp_path / "serve.log"
    with log.open("wb") as sink:
        server = subprocess.Popen(
            [sys.executable, "-m", "crowdgrasp.cli", "serve", "--seed", "9", "--no-worker", "--port", str(port),
             "--bridge-port", str(bridge_port), "--data-dir", str(tmp_path / "data")],
            stdout=sink, stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ))
    children: list[psutil.Process] = []
    try:
        # the bridge is started before the web process serves: its command line is all this test needs
        deadline = time.monotonic() + 60
        commands: list[str] = []
        while not any(" bridge " in c for c in commands) and time.monotonic() < deadline:
            assert server.poll() is None, f"crowdgrasp serve exited early: {log.read_text()[-3000:]}"
            time.sleep(0.2)
            children = psutil.Process(server.pid).children(recursive=True)
            commands = [_command(child) for child in children]
        assert any(" bridge " in c and " --sim --seed 9 " in c for c in commands), commands
    finally:
        stop_process(server, timeout=40)
        psutil.wait_procs(children, timeout=10)
