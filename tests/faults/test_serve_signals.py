"""``crowdgrasp serve`` stopped by SIGTERM (systemd, docker stop, a CI runner) or SIGINT (Ctrl-C): every
child it started (the Celery worker with its pool, the simulated robot) stops too, and the web and
bridge ports are free afterwards. Before, uvicorn re-raised the captured SIGTERM and the process died
without its clean-up, leaving the worker and the robot running, orphaned, on the bridge port."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import psutil
import pytest

from tests.conftest import kill_leftovers, stop_process
from tests.e2e.conftest import ROOT, free_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


def _port_free(port: int) -> bool:
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _accepting(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def _wait_until_up(server: subprocess.Popen[bytes], url: str, bridge_port: int, log: Path) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"crowdgrasp serve exited early: {log.read_text()[-3000:]}")
        try:
            health = httpx.get(f"{url}/api/v1/health", params={"workers": "true"}, timeout=8).json()
            if health.get("workers") == "ok" and _accepting(bridge_port):
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise RuntimeError(f"crowdgrasp serve, its worker or its robot did not come up in 60 s: {log.read_text()[-3000:]}")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_serve_stops_every_child_on_a_signal(tmp_path: Path, signum: signal.Signals) -> None:
    port, bridge_port = free_port(), free_port()
    log = tmp_path / "serve.log"
    with log.open("wb") as sink:
        server = subprocess.Popen(
            [sys.executable, "-m", "crowdgrasp.cli", "serve", "--port", str(port), "--bridge-port", str(bridge_port),
             "--data-dir", str(tmp_path / "data")], stdout=sink, stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ))
    children: list[psutil.Process] = []
    try:
        _wait_until_up(server, f"http://127.0.0.1:{port}", bridge_port, log)
        children = psutil.Process(server.pid).children(recursive=True)
        commands = [" ".join(child.cmdline()) for child in children]
        assert any(" worker " in c for c in commands), commands
        assert any(" bridge " in c and "--sim" in c for c in commands), commands
        assert len(children) >= 3, commands  # worker, its pool process, the robot

        assert stop_process(server, timeout=40, signum=signum), f"serve still ran 40 s after {signum.name}"
        _, alive = psutil.wait_procs(children, timeout=5)
        assert alive == [], [(p.pid, " ".join(p.cmdline())) for p in alive]
        assert _port_free(bridge_port) and _port_free(port)
        assert server.returncode != 0 or signum == signal.SIGINT  # SIGTERM: 143, as a killed process reports
        text = log.read_text()
        assert "Traceback" not in text.split("Shutting down")[-1], text[-3000:]
    finally:
        stop_process(server, timeout=5)  # only if the test failed before it stopped
        kill_leftovers(children)
