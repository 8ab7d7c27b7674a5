"""Teleoperation in a real browser against the real backend and the simulated PR2: a first-time participant
picks, labels and places an object; the session timer ends a session; the link survives a bridge restart."""

from __future__ import annotations

import time
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
from playwright.sync_api import Page, expect

from tests.e2e.conftest import RobotPlatform, screenshot
from tests.e2e.participant import (
    camera_image, click_in_image, drag_marker, find_round_fruit, frames, join_and_begin, sign_up, tool_position,
    wait_for_frames, wait_until,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

TABLE_TOP = 0.55
ASSIST_Z = TABLE_TOP + 0.15
SHOULDER_Y = {"l": 0.188, "r": -0.188}
# the six sections as robot_bridge/sim/scene.py lays them out: (x range, y range) in base_footprint
SECTIONS = {row * 3 + col + 1: ((0.37 + row * 0.25, 0.62 + row * 0.25), (0.6 - (col + 1) * 0.4, 0.6 - col * 0.4))
            for row in range(2) for col in range(3)}


def settle(page: Page, arm: str, z: float | None = None, timeout: float = 15) -> np.ndarray:
    """Wait until the gripper has stopped moving (and is at height z when given)."""
    last: list[np.ndarray] = []

    def still() -> np.ndarray | None:
        now = tool_position(page, arm)
        if now is None:
            return None
        last.append(now)
        if len(last) < 3:
            return None
        moved = np.linalg.norm(last[-1] - last[-3])
        if moved < 0.003 and (z is None or abs(now[2] - z) < 0.012):
            return now
        return None

    return wait_until(still, timeout, f"the {arm} gripper to settle" + (f" at z={z:.3f}" if z else ""), every=0.25)  # type: ignore[return-value]


def press(page: Page, key: str, times: int = 1) -> None:
    for _ in range(times):
        page.keyboard.press(key)
        time.sleep(0.12)  # each press is a new goal: let the throttle pass it on


def test_first_participant_picks_labels_and_places(robot_platform: RobotPlatform, gl_page: Page) -> None:
    page = gl_page
    sign_up(page, robot_platform.url, "picker@example.org", "Robin")
    join_and_begin(page)
    wait_for_frames(page, 3)
    expect(page.get_by_test_id("link-status")).to_have_text("Connected")
    page.wait_for_function("window.crowdgraspTeleop && window.crowdgraspTeleop.toolPosition('l') !== null")
    screenshot(page, "10-teleop-start")

    # the marker: drag the left gripper's up arrow upwards on screen; the gripper follows
    start = settle(page, "l")
    drag_marker(page, "l", "z+", 0, -70)
    wait_until(lambda: (p := tool_position(page, "l")) is not None and p[2] > start[2] + 0.03, 10, "the marker drag to lift the gripper")
    assert page.evaluate("window.crowdgraspTeleop.goalLatencyMs()") < 50
    screenshot(page, "11-marker-dragged")

    # the assist: click a round fruit in the head camera picture with the arm on its side
    image = camera_image(page)
    u, v, _ = find_round_fruit(image)
    arm = "l" if u < image.shape[1] / 2 else "r"
    page.keyboard.press("1" if arm == "l" else "2")
    expect(page.get_by_test_id("click-mode-assist")).to_have_class("selected")
    cycle_started = time.time()
    click_in_image(page, u, v)
    expect(page.get_by_test_id("feedback")).to_contain_text("Moving the")
    above = settle(page, arm, ASSIST_Z)
    screenshot(page, "12-assist-above-object")

    # lower with the keyboard, close, lift: the robot reports the pickup and asks for a label
    press(page, "Shift+F", 2)
    press(page, "F", 2)
    settle(page, arm, ASSIST_Z - 0.12)
    press(page, "c")
    expect(page.get_by_test_id("feedback")).to_contain_text("You've got it", timeout=10_000)
    press(page, "Shift+R", 2)
    expect(page.get_by_test_id("label-prompt")).to_be_visible(timeout=20_000)
    screenshot(page, "13-label-prompt")
    label = "round fruit"
    page.get_by_test_id("label-input").fill(label)
    page.get_by_test_id("label-submit").click()
    expect(page.get_by_test_id("label-prompt")).to_be_hidden()
    expect(page.get_by_test_id("score-value")).not_to_have_text("0", timeout=15_000)
    score_after_pickup = int(page.get_by_test_id("score-value").inner_text())
    section = int(page.get_by_test_id("session").get_attribute("data-highlighted") or 0)
    assert 1 <= section <= 6
    expect(page.get_by_test_id("view-panel")).to_have_attribute("data-highlight-drawn", "true")
    screenshot(page, "14-highlighted-section")

    # place: click the highlighted section in the picture (where it is nearest this arm), lower, open
    (x0, x1), (y0, y1) = SECTIONS[section]
    px = float(np.clip(0.45, x0 + 0.09, x1 - 0.09))  # well inside, yet within the arm's reach
    py = float(np.clip(SHOULDER_Y[arm], y0 + 0.09, y1 - 0.09))
    target = page.evaluate(f"window.crowdgraspTeleop.project({px}, {py}, {TABLE_TOP + 0.03})")
    assert target is not None
    box = page.get_by_test_id("camera-image").bounding_box()
    assert box is not None
    page.mouse.click(box["x"] + target[0], box["y"] + target[1])
    settle(page, arm, ASSIST_Z, timeout=20)
    press(page, "Shift+F", 2)
    press(page, "F")
    settle(page, arm, ASSIST_Z - 0.11)  # the object's bottom just above the table: it must not roll away
    press(page, "o")
    time.sleep(0.8)
    press(page, "Shift+R", 3)
    expect(page.get_by_test_id("feedback")).to_contain_text("Perfect placement", timeout=20_000)
    cycle = time.time() - cycle_started
    page.wait_for_function(f"Number(document.querySelector('[data-testid=score-value]').textContent) > {score_after_pickup}", timeout=15_000)
    screenshot(page, "15-placed-score")
    print(f"pick-label-place cycle: {cycle:.1f} s (from the assist click)")
    assert cycle <= 90

    with robot_platform.researcher() as researcher:
        grasps = researcher.get("/grasps", params={"label": label}).raise_for_status().json()
        assert grasps["total"] >= 1
        record = grasps["items"][0]
        assert record["raw_label"] == label and record["success"] is True
        assert record["placement_section"] == section and record["placement_hit"] is True

    page.get_by_test_id("end-session").click()
    expect(page.get_by_test_id("summary")).to_contain_text(label)
    expect(page.get_by_test_id("summary-score")).not_to_have_text("0")
    screenshot(page, "16-summary")


def test_the_timer_ends_the_session(robot_platform: RobotPlatform, gl_page: Page) -> None:
    now = datetime.now(timezone.utc)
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
    from tests.e2e.participant import pass_tutorial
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
    page.get_by_test_id("end-session").click()
    expect(page.get_by_test_id("summary")).to_be_visible()
