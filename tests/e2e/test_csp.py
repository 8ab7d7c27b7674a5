"""The security headers against the built frontend in Chromium: the Content-Security-Policy blocks
nothing the pages need (scripts, inline styles, WebGL, the camera frames over the bridge's WebSocket,
charts), on the participant pages, the teleoperation page with a live robot, and every dashboard page.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import httpx
import pytest
from playwright.sync_api import ConsoleMessage, Page, expect

from tests.e2e.conftest import RobotPlatform, _page, screenshot
from tests.e2e.participant import join_and_begin, sign_up

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

DASHBOARD_PAGES = ("home", "studies", "live", "grasps", "labels", "merges", "models", "evaluations", "report",
                   "recognize", "admin")

# every violation of the document's policy, reported by the browser itself
RECORD_VIOLATIONS = """
window.__cspViolations = [];
document.addEventListener("securitypolicyviolation", (e) => {
  window.__cspViolations.push(`${e.violatedDirective} blocked ${e.blockedURI} (${e.sourceFile}:${e.lineNumber})`);
});
"""


@pytest.fixture
def watched(gl_browser) -> Iterator[tuple[Page, list[str]]]:  # noqa: ANN001
    """A page under the app's policy (the other tests' pages bypass it), and every CSP complaint of its
    console (they survive navigations, unlike the events)."""
    complaints: list[str] = []

    def complaint(message: ConsoleMessage) -> None:
        if "Content Security Policy" in message.text:
            complaints.append(message.text)

    for page in _page(gl_browser, 1280, 860, bypass_csp=False):
        page.on("console", complaint)
        page.add_init_script(RECORD_VIOLATIONS)
        yield page, complaints


def poll(page: Page, expression: str, timeout: float, what: str) -> None:
    """Wait until ``expression`` is true in the page: evaluated from here, since the page's own
    wait_for_function needs eval, which the policy refuses."""
    deadline = time.time() + timeout
    while not page.evaluate(expression):
        assert time.time() < deadline, f"{what} within {timeout:.0f} s"
        time.sleep(0.2)


def violations(page: Page, complaints: list[str]) -> list[str]:
    return [*page.evaluate("window.__cspViolations || []"), *complaints]


def test_the_server_sends_the_headers(robot_platform: RobotPlatform) -> None:
    for path in ("/", "/api/v1/health", "/assets/nowhere.js"):
        headers = httpx.get(f"{robot_platform.url}{path}", timeout=5).headers
        assert "frame-ancestors 'none'" in headers["content-security-policy"], path
        assert headers["x-frame-options"] == "DENY" and headers["x-content-type-options"] == "nosniff", path


def test_teleoperation_runs_under_the_policy(robot_platform: RobotPlatform, watched: tuple[Page, list[str]]) -> None:
    page, complaints = watched
    sign_up(page, robot_platform.url, "csp@example.org", "Casey")
    join_and_begin(page)
    # camera frames: data: images over the bridge's WebSocket (another port); the 3-D view in WebGL
    poll(page, "Number(document.querySelector('[data-testid=view-panel]')?.dataset.frames ?? 0) >= 3", 30,
         "three camera frames")
    expect(page.get_by_test_id("link-status")).to_have_text("Connected")
    poll(page, "!!(window.crowdgraspTeleop && window.crowdgraspTeleop.toolPosition('l') !== null)", 30,
         "the robot's grippers in the 3-D view")
    screenshot(page, "csp-teleop")
    assert violations(page, complaints) == []
    page.get_by_test_id("end-session").click()
    expect(page.get_by_test_id("summary")).to_be_visible()
    assert violations(page, complaints) == []
    robot_platform.end_live_sessions()


def test_every_dashboard_page_runs_under_the_policy(robot_platform: RobotPlatform,
                                                    watched: tuple[Page, list[str]]) -> None:
    page, complaints = watched
    email, password = (robot_platform.data_dir / "researcher-login.txt").read_text().split()
    page.goto(f"{robot_platform.url}/#/login")
    page.get_by_test_id("email").fill(email)
    page.get_by_test_id("password").fill(password)
    page.get_by_test_id("submit").click()  # a POST with the cookie's Origin: the app's own
    expect(page.get_by_test_id("page-home")).to_be_visible()
    for name in DASHBOARD_PAGES:
        page.goto(f"{robot_platform.url}/#/dash/{name}")
        expect(page.get_by_test_id(f"page-{name}")).to_be_visible()
        page.wait_for_load_state("networkidle")
        if name in ("home", "live"):
            screenshot(page, f"csp-dashboard-{name}")
    assert violations(page, complaints) == []
