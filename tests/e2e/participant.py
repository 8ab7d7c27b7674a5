"""A scripted participant for the browser tests: the gestures a person makes on CrowdGrasp's pages."""

from __future__ import annotations

import base64
import io
import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from playwright.sync_api import Page, expect

from crowdgrasp.study.bot import SECTIONS, SHOULDER_Y, TABLE_TOP, round_fruits, wait_until

__all__ = ["round_fruits", "wait_until"]  # the browser tests import them from here too


def sign_up(page: Page, url: str, email: str, name: str = "") -> None:
    page.goto(f"{url}/#/register")
    if name:
        page.get_by_test_id("name").fill(name)
    page.get_by_test_id("email").fill(email)
    page.get_by_test_id("password").fill("a-good-password")
    page.get_by_test_id("submit").click()
    expect(page.get_by_test_id("studies")).to_be_visible()


def pass_tutorial(page: Page) -> None:
    """Do each practice task of the first-session tutorial the way it asks (click, key, button, typing)."""
    expect(page.get_by_test_id("tutorial-step-1")).to_be_visible()
    page.get_by_test_id("tutorial-orange").click()
    page.get_by_test_id("tutorial-next").click()
    expect(page.get_by_test_id("tutorial-step-2")).to_be_visible()
    for _ in range(4):
        page.keyboard.press("f")
    page.get_by_test_id("tutorial-next").click()
    expect(page.get_by_test_id("tutorial-step-3")).to_be_visible()
    page.get_by_test_id("tutorial-close").click()
    page.get_by_test_id("tutorial-next").click()
    expect(page.get_by_test_id("tutorial-step-4")).to_be_visible()
    page.get_by_test_id("tutorial-label").fill("orange")
    page.get_by_test_id("tutorial-next").click()


def join_and_begin(page: Page, study_link: int = 0, tutorial: bool = True) -> None:
    page.get_by_test_id("studies").get_by_role("link").nth(study_link).click()
    page.get_by_test_id("join").click()
    if tutorial:
        pass_tutorial(page)
    page.get_by_test_id("begin").click()
    expect(page.get_by_test_id("session")).to_be_visible()


def wait_for_frames(page: Page, at_least: int = 1, timeout: float = 20) -> None:
    page.wait_for_function(f"Number(document.querySelector('[data-testid=view-panel]')?.dataset.frames ?? 0) >= {at_least}",
                           timeout=timeout * 1000)


def frames(page: Page) -> int:
    return int(page.get_by_test_id("view-panel").get_attribute("data-frames") or 0)


def camera_image(page: Page) -> np.ndarray:
    """The picture on screen, as the participant sees it (RGB array)."""
    from PIL import Image

    src = page.get_by_test_id("camera-image").get_attribute("src") or ""
    data = base64.b64decode(src.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def find_round_fruit(image: np.ndarray) -> tuple[float, float, float]:
    """The round fruit a person would click first (see ``round_fruits``): (u, v, area) in image pixels."""
    fruits = round_fruits(image)
    assert fruits, "no round fruit on the table in the head camera picture"
    return fruits[0]


def click_in_image(page: Page, u: float, v: float) -> None:
    """Click image pixel (u, v) of the camera picture, whatever size it is shown at."""
    box = page.get_by_test_id("camera-image").bounding_box()
    assert box is not None
    natural = page.evaluate("(() => { const i = document.querySelector('[data-testid=camera-image]'); return [i.naturalWidth, i.naturalHeight]; })()")
    page.mouse.click(box["x"] + (u + 0.5) * box["width"] / natural[0], box["y"] + (v + 0.5) * box["height"] / natural[1])


def tool_position(page: Page, arm: str) -> np.ndarray | None:
    value = page.evaluate(f"window.crowdgraspTeleop?.toolPosition('{arm}')")
    return None if value is None else np.asarray(value)


def drag_marker(page: Page, arm: str, handle: str, dx: float, dy: float, steps: int = 8) -> None:
    """Press on one of the marker's handles in the 3D view and drag it by (dx, dy) screen pixels."""
    point = page.evaluate(f"window.crowdgraspTeleop.handle('{arm}', '{handle}')")
    box = page.get_by_test_id("scene").bounding_box()
    assert point is not None and box is not None
    x, y = box["x"] + point[0], box["y"] + point[1]
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + dx, y + dy, steps=steps)
    page.mouse.up()


ASSIST_Z = TABLE_TOP + 0.15  # where the assist puts the tool frame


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


CLEAR_RADIUS = 0.075  # m around a placement spot that must show bare table: a fruit's radius, and room to settle
SECTION_MARGIN = 0.06  # m from a spot to its section's edges: the fruit's centre stays well inside
REACH = 0.76  # m from the shoulder in the table's plane: within the arm's reach pointing down (ARM_REACH)


def clear_spot_in_section(page: Page, section: int, arm: str) -> tuple[float, float]:
    """Where to put the held object down in ``section`` (x, y on the table, base_footprint), as a person
    picks a spot: one where the picture shows bare section within ``CLEAR_RADIUS``, as near the section's
    middle on this arm's side as the arm reaches. The highlighted section is painted green on the table,
    so bare table is the colour most of the section's pixels have; objects, their shadows and the arm
    are not. The clearest spot when none is wholly bare."""
    image = camera_image(page).astype(float) / 255
    height, width = image.shape[:2]
    box = page.get_by_test_id("camera-image").bounding_box()
    assert box is not None
    (x0, x1), (y0, y1) = SECTIONS[section]
    # the middle of the section's depth (a fruit let go often rolls a few cm towards the robot), on the
    # arm's side of it
    preferred = np.array([(x0 + x1) / 2, np.clip(SHOULDER_Y[arm], y0 + 0.1, y1 - 0.1)])

    def pixels(points: list[tuple[float, float]]) -> np.ndarray:
        """The picture's colours at table points, NaN where a point is outside the picture."""
        projected = page.evaluate("([points, z]) => points.map(([x, y]) => window.crowdgraspTeleop.project(x, y, z))",
                                  [[list(p) for p in points], TABLE_TOP])
        colours = np.full((len(points), 3), np.nan)
        for i, uv in enumerate(projected):
            if uv is None:
                continue
            u, v = int(uv[0] * width / box["width"]), int(uv[1] * height / box["height"])
            if 0 <= u < width and 0 <= v < height:
                colours[i] = image[v, u]
        return colours

    grid = [(float(x), float(y)) for x in np.arange(x0 + 0.01, x1, 0.01) for y in np.arange(y0 + 0.01, y1, 0.01)]
    bare = np.nanmedian(pixels(grid), axis=0)
    ring = [(r * np.cos(a), r * np.sin(a)) for r in (0.0, 0.025, 0.05, CLEAR_RADIUS) for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)]
    grid_spots = [np.array([x, y]) for x in np.arange(x0 + SECTION_MARGIN, x1 - SECTION_MARGIN + 1e-9, 0.02)
                  for y in np.arange(y0 + SECTION_MARGIN, y1 - SECTION_MARGIN + 1e-9, 0.02)]
    candidates = [c for c in [preferred, *grid_spots] if np.hypot(c[0], c[1] - SHOULDER_Y[arm]) < REACH]
    candidates.sort(key=lambda c: float(np.linalg.norm(c - preferred)))
    best, best_fraction = (candidates or [preferred])[0], -1.0
    for spot in candidates:
        # within the section only: its boundary lines are not bare section, and the fruit's centre stays
        # SECTION_MARGIN inside them
        around = [(spot[0] + dx, spot[1] + dy) for dx, dy in ring]
        colours = pixels([(x, y) for x, y in around if x0 + 0.012 < x < x1 - 0.012 and y0 + 0.012 < y < y1 - 0.012])
        fraction = float(np.mean(np.linalg.norm(colours - bare, axis=1) < 0.1))  # NaN compares False: not seen
        if fraction == 1.0:
            return float(spot[0]), float(spot[1])
        if fraction > best_fraction:
            best, best_fraction = spot, fraction
    return float(best[0]), float(best[1])


@dataclass
class PickResult:
    cycle_s: float
    label: str
    section: int
    score_after_pickup: int


def pick_label_place(page: Page, label: str, shot: Callable[[str], object] = lambda name: None) -> PickResult:
    """One pick-label-place cycle as a participant does it: click a fruit in the head camera picture (the
    assist), lower with the keyboard, close, lift, label, click the green section, lower, open."""
    # the assist: click a round fruit in the head camera picture with the arm on its side
    image = camera_image(page)
    u, v, _ = find_round_fruit(image)
    arm = "l" if u < image.shape[1] / 2 else "r"
    page.keyboard.press("1" if arm == "l" else "2")
    expect(page.get_by_test_id("click-mode-assist")).to_have_class("selected")
    started = time.time()
    click_in_image(page, u, v)
    expect(page.get_by_test_id("feedback")).to_contain_text("Moving the")
    settle(page, arm, ASSIST_Z)
    shot("12-assist-above-object")

    # lower with the keyboard, close, lift: the robot reports the pickup and asks for a label
    press(page, "Shift+F", 2)
    press(page, "F", 2)
    settle(page, arm, ASSIST_Z - 0.12)
    press(page, "c")
    expect(page.get_by_test_id("feedback")).to_contain_text("You've got it", timeout=10_000)
    press(page, "Shift+R", 2)
    expect(page.get_by_test_id("label-prompt")).to_be_visible(timeout=20_000)
    shot("13-label-prompt")
    page.get_by_test_id("label-input").fill(label)
    page.get_by_test_id("label-submit").click()
    expect(page.get_by_test_id("label-prompt")).to_be_hidden()
    expect(page.get_by_test_id("score-value")).not_to_have_text("0", timeout=15_000)
    score_after_pickup = int(page.get_by_test_id("score-value").inner_text())
    section = int(page.get_by_test_id("session").get_attribute("data-highlighted") or 0)
    assert 1 <= section <= 6
    expect(page.get_by_test_id("view-panel")).to_have_attribute("data-highlight-drawn", "true")
    shot("14-highlighted-section")

    # place: click a clear spot of the highlighted section in the picture (where it is nearest this arm),
    # lower, open; a fruit let go on another object rolls off it, out of the section
    px, py = clear_spot_in_section(page, section, arm)
    target = page.evaluate(f"window.crowdgraspTeleop.project({px}, {py}, {TABLE_TOP + 0.03})")
    assert target is not None
    box = page.get_by_test_id("camera-image").bounding_box()
    assert box is not None
    page.mouse.click(box["x"] + target[0], box["y"] + target[1])
    wait_until(lambda: (p := tool_position(page, arm)) is not None and np.hypot(p[0] - px, p[1] - py) < 0.02, 20,
               f"the {arm} gripper above the placement spot ({px:.2f}, {py:.2f})")
    settle(page, arm, ASSIST_Z, timeout=20)
    press(page, "Shift+F", 2)
    press(page, "F")
    settle(page, arm, ASSIST_Z - 0.11)  # the object's bottom just above the table: it must not roll away
    press(page, "o")
    time.sleep(0.8)
    press(page, "Shift+R", 3)
    expect(page.get_by_test_id("feedback")).to_contain_text(re.compile("Perfect placement|Placed"), timeout=20_000)
    assert "Perfect placement" in page.get_by_test_id("feedback").inner_text(), \
        f"missed the green section {section}: {page.get_by_test_id('feedback').inner_text()}"
    return PickResult(time.time() - started, label, section, score_after_pickup)
