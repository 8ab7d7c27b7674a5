"""``crowdgrasp bridge`` as a real process: starts, serves an authenticated client, stops on SIGTERM."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from bridge_helpers import ROBOT_ID, SECRET, grant, recv_json
from click.testing import CliRunner
from websockets.sync.client import connect

from robot_bridge.cli import bridge

pytestmark = pytest.mark.timeout(120)


def test_cli_rejects_conflicting_options() -> None:
    runner = CliRunner()
    result = runner.invoke(bridge, ["--robot-id", "1", "--sim", "--upstream", "ws://x:1", "--secret", "s"])
    assert result.exit_code != 0 and "give one of --sim, --upstream and --ros2" in result.output
    for pair in (["--sim", "--ros2"], ["--upstream", "ws://x:1", "--ros2"]):
        result = runner.invoke(bridge, ["--robot-id", "1", *pair, "--secret", "s"])
        assert result.exit_code != 0 and "give one of --sim, --upstream and --ros2" in result.output, pair
    result = runner.invoke(bridge, ["--robot-id", "1", "--sim", "--domain-id", "3", "--secret", "s"])
    assert result.exit_code != 0 and "--domain-id goes with --ros2" in result.output
    result = runner.invoke(bridge, ["--robot-id", "1", "--upstream", "http://x", "--secret", "s"])
    assert result.exit_code != 0 and "ws://" in result.output
    result = runner.invoke(bridge, ["--robot-id", "1", "--secret", "s", "--topic", "nonsense=/x"])
    assert result.exit_code != 0 and "FIELD=/name" in result.output
    result = runner.invoke(bridge, ["--robot-id", "1"], env={"CROWDGRASP_ROBOT_SECRET": ""})
    assert result.exit_code != 0 and "--secret" in result.output


@pytest.mark.slow
def test_cli_serves_the_simulated_robot_and_stops_cleanly(tmp_path: Path) -> None:
    env = {**os.environ, "CROWDGRASP_ROBOT_SECRET": SECRET}
    process = subprocess.Popen(
        [sys.executable, "-m", "crowdgrasp.cli", "bridge", "--robot-id", ROBOT_ID, "--sim", "--port", "0",
         "--spool-dir", str(tmp_path), "--seed", "2"],
        env=env, stderr=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[2],
    )
    try:
        port = None
        deadline = time.monotonic() + 60
        assert process.stderr is not None
        while port is None and time.monotonic() < deadline:
            line = process.stderr.readline()
            if not line:
                break
            match = re.search(r"ready on ws://[^:]+:(\d+)", line)
            port = int(match.group(1)) if match else None
        assert port, "bridge did not report readiness"
        with connect(f"ws://127.0.0.1:{port}", open_timeout=5) as ws:
            ws.send(json.dumps(grant("watch")))
            ws.send(json.dumps({"op": "call_service", "id": "t", "service": "/rosapi/topics", "args": {}}))
            reply = recv_json(ws, timeout=10)
            assert reply["id"] == "t" and "/joint_states" in reply["values"]["topics"]
        process.send_signal(signal.SIGTERM)
        assert process.wait(30) == 0
        assert (tmp_path / "table-state.json").exists()  # the next run starts where this one left the objects
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
