"""Issue 12's "Done when": a participant in a real browser drives the simulated PR2 over real DDS.

The web process, the simulated PR2 as a ROS 2 process of its own (``crowdgrasp sim --ros2``) and
``crowdgrasp bridge --ros2`` as one node of that graph run as three processes, on this run's own
domain with discovery on loopback (what ``crowdgrasp serve --ros2`` starts, with seeds). The participant picks, labels and places an object with the
teleop page; the grasp record reaches the backend with its cloud.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Page, expect

from tests.conftest import stop_process
from tests.e2e.conftest import ADMIN_EMAIL, ADMIN_PASSWORD, ROOT, free_port, screenshot
from tests.e2e.participant import join_and_begin, pick_label_place, sign_up, wait_for_frames, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

# a domain of this run's own (never the default 0), distinct from tests/ros2's pid-based one
DOMAIN_ID = int(os.environ.get("CROWDGRASP_TEST_E2E_ROS_DOMAIN_ID") or 101 + os.getpid() % 100)


@dataclass
class Ros2Platform:
    url: str
    data_dir: Path

    def researcher(self) -> httpx.Client:
        email, password = (self.data_dir / "researcher-login.txt").read_text().split()
        login = httpx.post(f"{self.url}/api/v1/auth/login", json={"email": email, "password": password}, timeout=10)
        token = login.raise_for_status().json()["access_token"]
        return httpx.Client(base_url=f"{self.url}/api/v1", timeout=10, headers={"Authorization": f"Bearer {token}"})


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


@pytest.fixture(scope="module")
def ros2_platform(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Ros2Platform]:
    """The web process (``serve --no-bridge``), ``sim --ros2`` and ``bridge --ros2`` as three processes on one domain.

    ``serve --ros2`` starts the same two children, but without a seed: the sim and bridge here get
    test_teleop.py's seed 5, so the participant meets its table and its highlighted section.
    """
    data_dir = tmp_path_factory.mktemp("serve-ros2")
    port, bridge_port = free_port(), free_port()
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(DOMAIN_ID),
           "CROWDGRASP_SESSION_REAPER_INTERVAL_SECONDS": "0.5"}
    exe = [sys.executable, "-m", "crowdgrasp.cli"]
    url = f"http://127.0.0.1:{port}"
    children: list[subprocess.Popen[bytes]] = []
    with (data_dir / "processes.log").open("wb") as log:
        def start(*args: str, extra_env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
            child = subprocess.Popen([*exe, *args], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env={**env, **(extra_env or {})})
            children.append(child)
            return child

        def alive() -> None:
            if any(child.poll() is not None for child in children):
                raise RuntimeError(f"a platform process exited: {(data_dir / 'processes.log').read_text()[-3000:]}")

        try:
            start("serve", "--port", str(port), "--data-dir", str(data_dir), "--bridge-port", str(bridge_port), "--no-bridge",
                  "--no-worker")
            start("sim", "--ros2", "--domain-id", str(DOMAIN_ID), "--seed", "5", "--spool-dir", str(data_dir / "sim-ros2"))

            def healthy() -> bool:
                alive()
                try:
                    return httpx.get(f"{url}/api/v1/health", timeout=1).status_code == 200
                except httpx.HTTPError:
                    return False

            wait_until(healthy, 60, "crowdgrasp serve to answer", every=0.3)
            # an admin issues the robot's credentials, as tests/e2e/conftest.py's robot platform does
            subprocess.run([*exe, "users", "create", "--email", ADMIN_EMAIL, "--password", ADMIN_PASSWORD, "--role", "admin",
                            "--data-dir", str(data_dir)], check=True, cwd=ROOT, env=env, capture_output=True)
            with httpx.Client(base_url=f"{url}/api/v1", timeout=10) as admin:
                admin.post("/auth/login", json={"email": ADMIN_EMAIL, "password": ADMIN_PASSWORD}).raise_for_status()
                robot = next(r for r in admin.get("/robots").raise_for_status().json() if r["kind"] == "sim")
                credentials = admin.post(f"/robots/{robot['id']}/credentials").raise_for_status().json()
            start("bridge", "--robot-id", str(robot["id"]), "--ros2", "--domain-id", str(DOMAIN_ID), "--seed", "5",
                  "--host", "127.0.0.1", "--port", str(bridge_port), "--backend-url", url,
                  "--spool-dir", str(data_dir / "bridge-spool"),
                  extra_env={"CROWDGRASP_ROBOT_TOKEN": credentials["token"], "CROWDGRASP_ROBOT_SECRET": credentials["secret"]})
            wait_until(lambda: alive() or _listening(bridge_port), 60, "bridge --ros2 to listen", every=0.3)
            yield Ros2Platform(url, data_dir)
        finally:
            for child in reversed(children):
                stop_process(child, timeout=30)


def test_a_participant_picks_labels_and_places_over_dds(ros2_platform: Ros2Platform, gl_page: Page) -> None:
    started = time.time()
    page = gl_page
    sign_up(page, ros2_platform.url, "ros2-picker@example.org", "Kim")
    join_and_begin(page)
    wait_for_frames(page, 3, timeout=40)  # the head camera's CompressedImage, rendered by the sim process
    expect(page.get_by_test_id("link-status")).to_have_text("Connected")
    # the arm markers stand on the model from /crowdgrasp/robot_description and /tf, both made by FK over DDS
    page.wait_for_function("window.crowdgraspTeleop && window.crowdgraspTeleop.toolPosition('l') !== null", timeout=30_000)
    screenshot(page, "ros2-10-teleop-start")

    result = pick_label_place(page, "round fruit", shot=lambda name: screenshot(page, f"ros2-{name}"))
    print(f"ROS 2 pick-label-place: {result.cycle_s:.1f} s from the assist click, {time.time() - started:.1f} s in all")

    with ros2_platform.researcher() as researcher:
        def the_record() -> dict[str, object] | None:
            items = researcher.get("/grasps", params={"label": result.label}).raise_for_status().json()["items"]
            placed = [g for g in items if g.get("placement_section") is not None]
            return placed[0] if placed else None

        record = wait_until(the_record, 20, "the grasp record with its placement at the backend")
        assert isinstance(record, dict)
        assert record["raw_label"] == result.label and record["success"] is True
        assert record["placement_section"] == result.section and record["placement_hit"] is True
        cloud = researcher.get(f"/grasps/{record['id']}/cloud.pcd")
        cloud.raise_for_status()
        assert b"FIELDS x y z rgb" in cloud.content[:400]
        points = int(cloud.content.split(b"\nPOINTS ")[1].split(b"\n")[0])
        assert points > 200, f"the cloud has only {points} points"
