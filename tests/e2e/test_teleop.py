"""Teleoperation in a real browser against the real backend and the simulated PR2: a first-time participant
picks, labels and places an object; the session timer ends a session; the link survives a bridge restart."""

from __future__ import annotations

import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from playwright.sync_api import Page, expect

from tests.e2e.conftest import RobotPlatform, screenshot
from tests.e2e.participant import (
    drag_marker,
    frames,
    join_and_begin,
    pass_tutorial,
    pick_label_place,
    settle,
    sign_up,
    tool_position,
    wait_for_frames,
    wait_until,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture(autouse=True)
def robot_free_afterwards(robot_platform: RobotPlatform) -> Iterator[None]:
    """A test that fails mid-session would leave the robot held for the next; end whatever is still live."""
    yield
    robot_platform.end_live_sessions()


def test_first_participant_picks_labels_and_places(robot_platform: RobotPlatform, gl_page: Page) -> None:
    # the database's canonical objects: with no views yet, all of them are wanted
    with robot_platform.researcher() as researcher:
        study_id = researcher.get("/studies").raise_for_status().json()[0]["id"]  # the seeded study the participant joins
        for name, aliases in (("round fruit", ["orange", "apple", "lemon"]), ("banana", [])):
            researcher.post("/objects", json={"name": name, "description": "", "aliases": aliases,
                                              "study_id": study_id}).raise_for_status()
    page = gl_page
    sign_up(page, robot_platform.url, "picker@example.org", "Robin")
    join_and_begin(page)
    wait_for_frames(page, 3)
    live_at = time.time()
    expect(page.get_by_test_id("link-status")).to_have_text("Connected")
    page.wait_for_function("window.crowdgraspTeleop && window.crowdgraspTeleop.toolPosition('l') !== null")
    expect(page.get_by_test_id("wanted")).to_contain_text("round fruit +5")
    expect(page.get_by_test_id("wanted")).to_contain_text("banana +5")
    screenshot(page, "10-teleop-start")

    # the marker: drag the left gripper's up arrow upwards on screen; the gripper follows
    start = settle(page, "l")
    drag_marker(page, "l", "z+", 0, -70)
    wait_until(lambda: (p := tool_position(page, "l")) is not None and p[2] > start[2] + 0.03, 10, "the marker drag to lift the gripper")
    # each drag sends its first goal at once; how fast (target <= 50 ms) is `make bench`'s figure
    # (tests.e2e.bench_teleop): on a busy machine a software-WebGL frame can hold one up for longer
    latencies = [page.evaluate("window.crowdgraspTeleop.goalLatencyMs()")]
    for dy in (50, -50):
        settle(page, "l")
        drag_marker(page, "l", "z+", 0, dy)
        latencies.append(page.evaluate("window.crowdgraspTeleop.goalLatencyMs()"))
    assert all(latency is not None and latency >= 0 for latency in latencies), f"first goal of each drag: {latencies} ms"
    screenshot(page, "11-marker-dragged")

    result = pick_label_place(page, "round fruit", shot=lambda name: screenshot(page, name))
    cycle = time.time() - live_at
    page.wait_for_function(f"Number(document.querySelector('[data-testid=score-value]').textContent) > {result.score_after_pickup}",
                           timeout=15_000)
    # the round fruit now has a view: only the banana is still wanted
    expect(page.get_by_test_id("wanted")).not_to_contain_text("round fruit", timeout=10_000)
    expect(page.get_by_test_id("wanted")).to_contain_text("banana +5")
    screenshot(page, "15-placed-score")
    # the cycle's time (target <= 90 s) is `make bench`'s figure, not a bound here
    print(f"pick-label-place cycle: {cycle:.1f} s from the first camera frame, {result.cycle_s:.1f} s from the assist click")
    label, section = result.label, result.section

    with robot_platform.researcher() as researcher:
        grasps = researcher.get("/grasps", params={"label": label}).raise_for_status().json()
        assert grasps["total"] >= 1
        record = grasps["items"][0]
        assert record["raw_label"] == label and record["success"] is True
        assert record["placement_section"] == section and record["placement_hit"] is True
        assert record["bonus_points"] == 5  # it was wanted

    page.get_by_test_id("end-session").click()
    expect(page.get_by_test_id("summary")).to_contain_text(label)
    expect(page.get_by_test_id("summary")).to_contain_text("wanted object, +5")
    expect(page.get_by_test_id("summary-score")).not_to_have_text("0")
    screenshot(page, "16-summary")


def test_the_timer_ends_the_session(robot_platform: RobotPlatform, gl_page: Page) -> None:
    now = datetime.now(UTC)
    with robot_platform.researcher() as researcher:
        study = researcher.post("/studies", json={
            "name": "One-minute trial", "description": "A short session.", "start_date": (now - timedelta(minutes=1)).isoformat(),
            "end_date": (now + timedelta(days=1)).isoformat(), "session_minutes": 1, "anonymous_allowed": True,
            "on_the_fly_allowed": True, "parallel_allowed": False, "repeatable": True}).raise_for_status().json()
        researcher.post(f"/studies/{study['id']}/conditions",
                        json={"name": "teleop", "interface": "teleop", "robot_id": robot_platform.robot_id}).raise_for_status()
    page = gl_page
    sign_up(page, robot_platform.url, "timer@example.org")
    page.goto(f"{robot_platform.url}/#/study/{study['id']}")
    page.get_by_test_id("join").click()
    pass_tutorial(page)
    page.get_by_test_id("begin").click()
    wait_for_frames(page)
    # under two minutes from the start: the warning shows at once
    expect(page.get_by_test_id("time-warning")).to_be_visible()
    screenshot(page, "20-two-minute-warning")
    expect(page.get_by_test_id("session-over")).to_be_visible(timeout=75_000)
    expect(page.get_by_test_id("summary")).to_be_visible(timeout=20_000)
    expect(page.get_by_test_id("summary-reason")).to_contain_text("Time's up")
    screenshot(page, "21-time-up-summary")


def test_reconnects_after_the_bridge_restarts(robot_platform: RobotPlatform, gl_page: Page) -> None:
    page = gl_page
    sign_up(page, robot_platform.url, "steady@example.org")
    join_and_begin(page)
    wait_for_frames(page, 2)
    robot_platform.stop_bridge()
    expect(page.get_by_test_id("link-banner")).to_contain_text("Lost the link to the robot", timeout=10_000)
    expect(page.get_by_test_id("camera-waiting")).to_be_visible()
    screenshot(page, "30-link-lost")
    robot_platform.start_bridge()
    expect(page.get_by_test_id("link-status")).to_have_text("Connected", timeout=40_000)
    before = frames(page)
    wait_for_frames(page, before + 3)  # the camera subscription came back
    expect(page.get_by_test_id("link-banner")).to_be_hidden()
    screenshot(page, "31-link-restored")

    # a pass the robot refuses (here: a tampered MAC kept by the tab) is replaced by a fresh one from the backend
    page.evaluate("""(() => {
        const key = Object.keys(sessionStorage).find((k) => k.startsWith('session-'));
        const grant = JSON.parse(sessionStorage.getItem(key));
        grant.auth.mac = '0'.repeat(128);
        sessionStorage.setItem(key, JSON.stringify(grant));
    })()""")
    page.reload()
    expect(page.get_by_test_id("link-status")).to_have_text("Connected", timeout=20_000)
    wait_for_frames(page, 2)

    # the marker's rings turn the gripper: a drag across the vertical ring changes the goal's orientation
    page.wait_for_function("window.crowdgraspTeleop.toolPosition('l') !== null")
    page.keyboard.press("1")
    page.keyboard.press("r")  # a first goal: the gripper's own orientation, 1 cm higher
    before = np.asarray(page.evaluate("window.crowdgraspTeleop.goal('l')")[3:])
    drag_marker(page, "l", "ring-z", 40, 25)
    after = np.asarray(page.evaluate("window.crowdgraspTeleop.goal('l')")[3:])
    turned = 2 * np.degrees(np.arccos(min(1.0, abs(float(before @ after)))))
    assert turned > 5, f"the ring drag turned the goal by {turned:.1f} degrees"
    settle(page, "l")

    # the other cameras, and pointing the head by clicking in its picture
    page.get_by_test_id("camera-l_forearm").click()
    expect(page.get_by_test_id("view-panel")).to_have_attribute("data-camera", "l_forearm")
    wait_for_frames(page, 2)
    screenshot(page, "32-forearm-camera")
    page.keyboard.press("v")
    page.keyboard.press("v")
    expect(page.get_by_test_id("view-panel")).to_have_attribute("data-camera", "head")
    tilt = page.evaluate("window.crowdgraspTeleop.joints().head_tilt_joint")
    page.get_by_test_id("click-mode-look").click()
    box = page.get_by_test_id("camera-image").bounding_box()
    assert box is not None
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] * 0.95)  # look lower
    wait_until(lambda: page.evaluate("window.crowdgraspTeleop.joints().head_tilt_joint") > tilt + 0.05 or None, 10,
               "the head to tilt down")
    page.get_by_test_id("end-session").click()
    expect(page.get_by_test_id("summary")).to_be_visible()


def test_a_busy_robot_is_explained(robot_platform: RobotPlatform, gl_page: Page) -> None:
    import hashlib
    import secrets

    import roslibpy

    # someone else (a researcher's script) holds control of the robot with a pass of their own
    t = int(time.time())
    end, rand = t + 120, secrets.token_hex(8)
    dest = f"robot:{robot_platform.robot_id}"
    mac = hashlib.sha512(f"{robot_platform.robot_secret}script{dest}{rand}{t}control{end}".encode()).hexdigest()
    other = roslibpy.Ros(host="127.0.0.1", port=robot_platform.bridge_port)
    other.authenticate(mac, "script", dest, rand, t, "control", end)
    other.run(timeout=10)
    try:
        page = gl_page
        sign_up(page, robot_platform.url, "patient@example.org")
        join_and_begin(page)
        expect(page.get_by_test_id("link-banner")).to_contain_text("The robot is busy", timeout=15_000)
        expect(page.get_by_test_id("link-status")).to_have_text("Robot busy")
        screenshot(page, "40-robot-busy")
    finally:
        other.close()
    page.get_by_test_id("retry-link").click()
    expect(page.get_by_test_id("link-status")).to_have_text("Connected", timeout=20_000)
    page.get_by_test_id("end-session").click()
    expect(page.get_by_test_id("summary")).to_be_visible()
