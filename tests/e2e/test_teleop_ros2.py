"""Issue 12's "Done when": a participant in a real browser drives the simulated PR2 over real DDS.

``crowdgrasp serve --ros2 --seed 5`` runs everything: the web process, the simulated PR2 as a ROS 2
process of its own (``crowdgrasp sim --ros2``) and ``crowdgrasp bridge --ros2`` as one node of that
graph, on a domain claimed for this run, discovery on loopback. Seed 5 is test_teleop.py's: the
participant meets its table and its highlighted sections. The participant picks, labels and places an
object with the teleop page; the grasp record reaches the backend with its cloud. Then another
participant's robot process dies mid-session: the page says the robot is not answering and turns its
controls off, and all is back when the sim is restarted.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import psutil
import pytest
from playwright.sync_api import Page, expect

from robot_bridge.ros2.domain import claim_domain
from tests.conftest import stop_process
from tests.e2e.conftest import ROOT, free_port, screenshot
from tests.e2e.participant import join_and_begin, pick_label_place, sign_up, wait_for_frames, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

SEED = 5  # test_teleop.py's table layout, so pick_label_place meets what it knows


@dataclass
class Ros2Platform:
    url: str
    data_dir: Path
    domain_id: int
    serve: subprocess.Popen[bytes]
    log_path: Path
    restarted: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def researcher(self) -> httpx.Client:
        email, password = (self.data_dir / "researcher-login.txt").read_text().split()
        login = httpx.post(f"{self.url}/api/v1/auth/login", json={"email": email, "password": password}, timeout=10)
        token = login.raise_for_status().json()["access_token"]
        return httpx.Client(base_url=f"{self.url}/api/v1", timeout=10, headers={"Authorization": f"Bearer {token}"})

    def sim_processes(self) -> list[psutil.Process]:
        """Every ``crowdgrasp sim --ros2`` of this platform: serve's child, or one this test restarted."""
        candidates = psutil.Process(self.serve.pid).children(recursive=True) + [psutil.Process(p.pid) for p in self.restarted
                                                                                 if p.poll() is None]
        found = []
        for process in candidates:
            try:
                command, alive = process.cmdline(), process.status() != psutil.STATUS_ZOMBIE
            except psutil.NoSuchProcess:  # ZombieProcess too: a killed sim serve has not reaped
                continue
            if "sim" in command and "--ros2" in command and alive:
                found.append(process)
        return found

    def kill_sim(self) -> None:
        """As a crash would: SIGKILL, no goodbye on the graph."""
        sims = self.sim_processes()
        assert len(sims) == 1, f"expected one sim process, found {sims}"
        sim = sims[0]
        sim.send_signal(signal.SIGKILL)

        def gone() -> bool:  # serve's child stays a zombie until serve reaps it at its own exit
            try:
                return sim.status() == psutil.STATUS_ZOMBIE
            except psutil.NoSuchProcess:
                return True

        wait_until(gone, 10, f"the killed sim (pid {sim.pid}) to be gone")

    def restart_sim(self) -> None:
        """The sim again on the platform's domain, as an operator (or systemd) would bring the robot back."""
        with self.log_path.open("ab") as log:
            self.restarted.append(subprocess.Popen(
                [sys.executable, "-m", "crowdgrasp.cli", "sim", "--ros2", "--domain-id", str(self.domain_id), "--seed",
                 str(SEED), "--spool-dir", str(self.data_dir / "sim-ros2")],
                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=platform_env(self.domain_id)))

    def log_tail(self) -> str:
        return self.log_path.read_text(errors="replace")[-3000:]


def platform_env(domain_id: int) -> dict[str, str]:
    return {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(domain_id),
            "CROWDGRASP_SESSION_REAPER_INTERVAL_SECONDS": "0.5"}


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


@pytest.fixture(scope="module")
def ros2_platform(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Ros2Platform]:
    """``crowdgrasp serve --ros2 --seed 5`` (no Celery worker: the record and its cloud need none)."""
    data_dir = tmp_path_factory.mktemp("serve-ros2")
    port, bridge_port = free_port(), free_port()
    claim = claim_domain()  # this run's own domain: another run's sim can never answer our bridge
    url = f"http://127.0.0.1:{port}"
    log_path = data_dir / "processes.log"
    with log_path.open("wb") as log:
        serve = subprocess.Popen(
            [sys.executable, "-m", "crowdgrasp.cli", "serve", "--ros2", "--domain-id", str(claim.domain_id), "--seed",
             str(SEED), "--port", str(port), "--bridge-port", str(bridge_port), "--data-dir", str(data_dir), "--no-worker"],
            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=platform_env(claim.domain_id))
    platform = Ros2Platform(url, data_dir, claim.domain_id, serve, log_path)
    try:
        def up() -> bool:
            if serve.poll() is not None:
                raise RuntimeError(f"crowdgrasp serve --ros2 exited: {platform.log_tail()}")
            try:
                healthy = httpx.get(f"{url}/api/v1/health", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False
            return healthy and _listening(bridge_port)

        wait_until(up, 90, "crowdgrasp serve --ros2 to answer and its bridge to listen", every=0.3)
        assert len(platform.sim_processes()) == 1, "serve --ros2 runs the sim as a process of its own"
        yield platform
    finally:
        stop_process(serve, timeout=30)  # SIGTERM: serve stops its sim and bridge
        for sim in platform.restarted:
            stop_process(sim, timeout=20)
        claim.release()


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
    page.get_by_test_id("end-session").click()  # the robot is free for the next participant
    expect(page.get_by_test_id("summary")).to_be_visible(timeout=20_000)


def test_the_participant_is_told_when_the_robot_process_dies_and_returns(ros2_platform: Ros2Platform,
                                                                          gl_page: Page) -> None:
    page = gl_page
    sign_up(page, ros2_platform.url, "ros2-crash@example.org", "Lee")
    join_and_begin(page)
    wait_for_frames(page, 2, timeout=40)
    robot_banner, gripper_open = page.get_by_test_id("robot-banner"), page.get_by_test_id("gripper-open")
    expect(robot_banner).to_be_hidden()
    expect(gripper_open).to_be_enabled()

    ros2_platform.kill_sim()
    # the bridge misses /joint_states for 1.5 s: robot_lost on goal_status and a status error to every client
    expect(robot_banner).to_be_visible(timeout=15_000)
    expect(robot_banner).to_contain_text("The robot is not answering")
    expect(gripper_open).to_be_disabled()
    expect(page.get_by_test_id("head-left")).to_be_disabled()
    expect(page.get_by_test_id("control-panel")).to_have_attribute("data-robot-lost", "")
    expect(page.get_by_test_id("link-status")).to_have_text("Connected")  # the bridge itself is still there
    screenshot(page, "ros2-20-robot-not-answering")

    ros2_platform.restart_sim()
    expect(robot_banner).to_be_hidden(timeout=90_000)  # a sim loads its objects and scene for a while
    expect(gripper_open).to_be_enabled()
    expect(page.get_by_test_id("head-left")).to_be_enabled()
    expect(page.get_by_test_id("feedback")).to_contain_text("The robot is back")
    frames_back = int(page.get_by_test_id("view-panel").get_attribute("data-frames") or 0)
    wait_for_frames(page, frames_back + 2, timeout=30)  # the restarted sim's camera reaches the page
    page.get_by_test_id("gripper-close").click()  # and commands reach it again
    page.wait_for_function("(window.crowdgraspTeleop.joints()['l_gripper_joint'] ?? 1) < 0.02", timeout=20_000)
    screenshot(page, "ros2-21-robot-back")
    assert len(ros2_platform.sim_processes()) == 1
