"""The real CLI: ``crowdgrasp bridge --ros2 --domain-id N`` on DDS, and what it says without ROS 2 installed."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import roslibpy
from bridge_helpers import ROBOT_ID, SECRET, grant

from tests.conftest import stop_process
from tests.ros2.conftest import DOMAIN_ID, Probe
from tests.ros2.generic_harness import wait_until

pytestmark = pytest.mark.timeout(90)
VENV_BIN = Path(sys.executable).parent
# Makes `import rclpy` fail in the child as on a machine without the ros2 extra.
HIDE_RCLPY = "import sys; sys.modules['rclpy'] = None; from crowdgrasp.cli import main; sys.argv[0] = 'crowdgrasp'; main()"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


@pytest.fixture()
def cli_bridge(tmp_path: Path) -> Iterator[tuple[int, subprocess.Popen[bytes], Path]]:
    port, log_path = _free_port(), tmp_path / "bridge.log"
    env = {**os.environ, "CROWDGRASP_ROBOT_SECRET": SECRET}
    env.pop("ROS_DOMAIN_ID", None)  # the flag alone must put it on this run's domain
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            [str(VENV_BIN / "crowdgrasp"), "bridge", "--ros2", "--domain-id", str(DOMAIN_ID), "--robot-id", ROBOT_ID,
             "--port", str(port), "--spool-dir", str(tmp_path / "spool")], stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 30
        while not _listening(port):
            assert process.poll() is None, f"bridge exited: {log_path.read_text()[-2000:]}"
            assert time.monotonic() < deadline, f"bridge not listening: {log_path.read_text()[-2000:]}"
            time.sleep(0.1)
        yield port, process, log_path
    finally:
        stop_process(process)


def test_cli_bridge_on_the_given_domain(cli_bridge: tuple[int, Any, Path], rclpy_node: Probe) -> None:
    from std_msgs.msg import String

    port, process, log_path = cli_bridge
    client = roslibpy.Ros(host="127.0.0.1", port=port)
    client.run(timeout=10)
    client.send_on_ready(roslibpy.Message(grant("control")))
    try:
        got: list[dict[str, Any]] = []
        roslibpy.Topic(client, "/cli_chatter", "std_msgs/String").subscribe(got.append)
        publisher = rclpy_node.node.create_publisher(String, "/cli_chatter", 10)
        deadline = time.monotonic() + 15
        while not got and time.monotonic() < deadline:
            publisher.publish(String(data="over DDS to the CLI bridge"))
            time.sleep(0.05)
        assert got, f"no message through the CLI bridge: {log_path.read_text()[-2000:]}"
        assert got[0] == {"data": "over DDS to the CLI bridge"}
        wait_until(lambda: f"/crowdgrasp_bridge_{ROBOT_ID.replace('-', '_')}" in client.get_nodes(), 10,
                   "the bridge node listed by /rosapi/nodes")
    finally:
        client.close()
    text = log_path.read_text()
    assert f"on domain {DOMAIN_ID}" in text and "(ros2) ready on ws://" in text


def test_cli_without_ros2_says_what_to_install(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-c", HIDE_RCLPY, "bridge", "--ros2", "--robot-id", "x", "--secret", SECRET, "--port", "0",
         "--spool-dir", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 1, result.stderr
    assert "ROS 2 support is not installed: pip install 'crowdgrasp[ros2]'" in result.stderr
    assert "Traceback" not in result.stderr


def test_the_web_process_and_the_worker_never_import_rclpy() -> None:
    probe = ("import sys; import backend.main, backend.cli, worker.tasks, robot_bridge.app, robot_bridge.cli, robot_bridge.ros2.graph; "
             "loaded = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'std_msgs', 'sensor_msgs')); "
             "print(loaded); sys.exit(1 if loaded else 0)")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"rclpy or message packages imported at import time: {result.stdout} {result.stderr[-2000:]}"
