"""A new researcher runs a study from the dashboard against the real ``crowdgrasp serve`` (worker and
simulated robot running): log in; create a study with two conditions and a week of slots (a weekly
pattern and a drag on the calendar, each previewed with its conflicts first); a scripted participant
(httpx + roslibpy) books a slot and runs a session with two pickups while the researcher watches it live
(the camera feed shows frames) and then ends it with a reason; the dataset zip downloaded from the page
re-imports with ``crowdgrasp dataset import``; a second researcher sees none of it.

With ``CROWDGRASP_DOCS_SCREENSHOTS=1`` the screenshots go to docs/img/ (docs/researcher-dashboard.md
shows them); otherwise to test-artifacts/dashboard/.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, date, datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import httpx
import pytest
from playwright.sync_api import Page, expect

from crowdgrasp.study.bot import RobotParticipant
from tests.conftest import stop_process
from tests.e2e.conftest import ARTIFACTS, ROOT, free_port
from tests.e2e.participant import wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

SHOTS = ROOT / "docs" / "img" if os.environ.get("CROWDGRASP_DOCS_SCREENSHOTS") == "1" else ARTIFACTS / "dashboard"
PASSWORD = "a-good-password"
COLLEAGUE = "colleague@example.com"
ADMIN = "admin@example.com"
OUTSIDER = "outsider@example.com"


def shot(page: Page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"dashboard-{name}.png"), full_page=True)


# --- the platform: crowdgrasp serve with its worker and simulated robot ---------------------------

@dataclass
class Platform:
    url: str
    data_dir: Path
    bridge_port: int

    def researcher_login(self) -> tuple[str, str]:
        email, password = (self.data_dir / "researcher-login.txt").read_text().split()
        return email, password

    def api(self, email: str, password: str) -> httpx.Client:
        client = httpx.Client(base_url=f"{self.url}/api/v1", timeout=20)
        client.post("/auth/login", json={"email": email, "password": password}).raise_for_status()
        return client


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Platform]:
    data_dir = tmp_path_factory.mktemp("dashboard-serve")
    port, bridge_port = free_port(), free_port()
    env = {**os.environ, "CROWDGRASP_SESSION_REAPER_INTERVAL_SECONDS": "0.5"}
    log = open(data_dir / "serve.log", "wb")
    process = subprocess.Popen(
        [sys.executable, "-m", "crowdgrasp.cli", "serve", "--port", str(port), "--data-dir", str(data_dir),
         "--bridge-port", str(bridge_port)], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}"

    def up() -> bool:
        if process.poll() is not None:
            raise RuntimeError(f"crowdgrasp serve exited: {(data_dir / 'serve.log').read_text()[-3000:]}")
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=1).status_code != 200:
                return False
            with socket.create_connection(("127.0.0.1", bridge_port), timeout=0.5):
                return True
        except (httpx.HTTPError, OSError):
            return False

    try:
        wait_until(up, 120, "crowdgrasp serve and its simulated robot", every=0.3)
        for email, role in ((COLLEAGUE, "researcher"), (OUTSIDER, "researcher"), (ADMIN, "admin")):
            subprocess.run([sys.executable, "-m", "crowdgrasp.cli", "users", "create", "--email", email, "--password", PASSWORD,
                            "--role", role, "--data-dir", str(data_dir)], check=True, cwd=ROOT, env=env, capture_output=True)
        yield Platform(url, data_dir, bridge_port)
    finally:
        stop_process(process, timeout=20)
        log.close()


# --- a participant over httpx + roslibpy ---------------------------------------------------------

class ParticipantRun(threading.Thread):
    """Signs up, books the study's first slot, waits for it, begins and makes two pickups; stays connected
    until the researcher ends the session."""

    def __init__(self, platform: Platform, study_id: int) -> None:
        super().__init__(daemon=True, name="participant")
        self.platform, self.study_id = platform, study_id
        self.client = httpx.Client(base_url=f"{platform.url}/api/v1", timeout=20)
        self.booked = threading.Event()
        self.session_id: int | None = None
        self.captured: list[dict[str, Any]] = []
        self.error: BaseException | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        robot: RobotParticipant | None = None
        try:
            self.client.post("/auth/register", json={"email": "pat@example.com", "password": PASSWORD,
                                                     "display_name": "Pat Participant"}).raise_for_status()
            slots = self.client.get(f"/studies/{self.study_id}/slots", params={"upcoming_only": True}).raise_for_status().json()
            slot = min(slots, key=lambda s: s["start"])
            appointment = self.client.post(f"/slots/{slot['id']}/book").raise_for_status().json()
            self.booked.set()
            wait = (datetime.fromisoformat(slot["start"]) - datetime.now(UTC)).total_seconds()
            time.sleep(max(0.0, wait) + 0.3)
            start = self.client.post(f"/appointments/{appointment['id']}/begin").raise_for_status().json()
            self.session_id = start["session_id"]
            robot = RobotParticipant(self.platform.bridge_port, start["auth"])
            for label in ("orange", "apple"):
                self.captured.append(robot.pick_and_label(label))
            self.stop.wait(120)
        except BaseException as exc:  # reported by the test, which owns the assertions
            self.error = exc
            self.booked.set()
        finally:
            if robot is not None:
                robot.close()


# --- the walkthrough -------------------------------------------------------------------------------

def local_zone_mid_morning(now: datetime) -> str:
    """A fixed-offset IANA zone where it is between 09:00 and 10:00 now, so a three-hour window of slots
    starting now never crosses midnight, whenever the test runs."""
    offset = (9 - now.hour) % 24
    offset = offset - 24 if offset > 12 else offset
    return "Etc/UTC" if offset == 0 else f"Etc/GMT{'-' if offset > 0 else '+'}{abs(offset)}"


def fill(page: Page, form: str, field: str, value: str) -> None:
    page.locator(f"[data-testid={form}] [data-testid=field-{field}]").fill(value)


def drag_on_calendar(page: Page, day: date, start: str, end: str) -> None:
    """Press on the calendar's cell for `day` at `start` (HH:MM) and release in the cell at `end`, as a
    researcher drags: the selection runs from `start` to the end of the `end` cell."""
    column = page.locator(f".fc-timegrid-col[data-date='{day.isoformat()}']")
    first = page.locator(f".fc-timegrid-slot-lane[data-time='{start}:00']")
    last = page.locator(f".fc-timegrid-slot-lane[data-time='{end}:00']")
    first.evaluate("el => el.scrollIntoView({ block: 'center' })")  # both cells on screen, in the calendar and the window
    col, top, bottom = column.bounding_box(), first.bounding_box(), last.bounding_box()
    assert col and top and bottom
    x = col["x"] + col["width"] / 2
    page.mouse.move(x, top["y"] + top["height"] * 0.25)
    page.mouse.down()
    page.mouse.move(x, bottom["y"] + bottom["height"] * 0.75, steps=6)
    page.mouse.up()


def test_researcher_runs_a_study_from_the_dashboard(served: Platform, gl_browser, tmp_path: Path) -> None:  # noqa: ANN001
    started = time.time()
    now = datetime.now(UTC)
    zone = local_zone_mid_morning(now)
    local = now.astimezone(ZoneInfo(zone))
    # bypass_csp: Playwright's wait_for_function evaluates its predicate, which the pages' CSP forbids
    # (tests/e2e/test_csp.py runs the pages under the policy)
    context = gl_browser.new_context(viewport={"width": 1300, "height": 900}, timezone_id=zone, accept_downloads=True,
                                     bypass_csp=True)
    page = context.new_page()
    page.set_default_timeout(20_000)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    console: list[str] = []
    page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))

    # log in: a researcher lands on the dashboard, whose first page links every task
    email, password = served.researcher_login()
    page.goto(f"{served.url}/#/login")
    page.get_by_test_id("email").fill(email)
    page.get_by_test_id("password").fill(password)
    page.get_by_test_id("submit").click()
    expect(page.get_by_test_id("page-home")).to_be_visible()
    for task in ("studies", "live", "grasps", "labels", "merges", "models", "evaluations", "recognize", "admin"):
        expect(page.get_by_test_id(f"home-task-{task}")).to_be_visible()
        expect(page.get_by_test_id(f"dash-nav-{task}")).to_be_visible()
    shot(page, "home")

    # create a study: a refused form says why next to the field and keeps what was typed
    page.get_by_test_id("dash-nav-studies").click()
    fill(page, "study-form", "session_minutes", "10")
    fill(page, "study-form", "start_date", local.date().isoformat())
    fill(page, "study-form", "end_date", (local.date() - timedelta(days=1)).isoformat())
    fill(page, "study-form", "name", "Kitchen objects")
    page.get_by_test_id("study-form-submit").click()
    expect(page.get_by_test_id("error-end_date")).to_contain_text("end_date must be after start_date")
    expect(page.locator("[data-testid=study-form] [data-testid=field-name]")).to_have_value("Kitchen objects")
    shot(page, "study-form-error")
    fill(page, "study-form", "end_date", (local.date() + timedelta(days=7)).isoformat())
    page.locator("[data-testid=study-form] [data-testid=field-description]").fill("Pick up kitchen objects and name them.")
    page.locator("[data-testid=study-form] [data-testid=field-repeatable]").check()
    page.get_by_test_id("study-form-submit").click()
    expect(page.get_by_test_id("study-conditions")).to_be_visible()
    page.get_by_test_id("dash-nav-studies").click()
    expect(page.get_by_test_id("studies-table")).to_contain_text("Kitchen objects")
    shot(page, "studies")
    page.locator("[data-testid^=open-study-]").first.click()
    page.get_by_test_id("study-tab-conditions").click()
    expect(page.get_by_test_id("study-conditions")).to_be_visible()
    study_id = int(page.get_by_test_id("page-study").get_attribute("data-study-id") or 0)

    # two conditions on the simulated robot
    for name in ("with assist", "without assist"):
        fill(page, "condition-form", "name", name)
        page.get_by_test_id("condition-form-submit").click()
        expect(page.get_by_test_id("conditions-table")).to_contain_text(name)
    shot(page, "study-conditions")

    # a week of slots from a weekly pattern, previewed on the calendar before anything is stored; the first
    # slot starts within a minute or so, for the participant below
    page.get_by_test_id("study-tab-schedule").click()
    expect(page.get_by_test_id("pattern-form")).to_be_visible()
    # the first whole minute at least 20 s away: the preview and the create must land before it starts
    soon = (datetime.now(UTC) + timedelta(seconds=20)).astimezone(ZoneInfo(zone))
    first_start = soon.replace(second=0, microsecond=0) + (timedelta(minutes=1) if soon.second or soon.microsecond else timedelta())
    fill(page, "pattern-form", "from_date", first_start.date().isoformat())
    fill(page, "pattern-form", "to_date", (first_start.date() + timedelta(days=6)).isoformat())
    for day in range(7):
        page.get_by_test_id(f"field-weekdays-{day}").check()
    fill(page, "pattern-form", "day_start", first_start.strftime("%H:%M"))
    fill(page, "pattern-form", "day_end", (first_start + timedelta(hours=3)).strftime("%H:%M"))
    page.get_by_test_id("pattern-form-submit").click()
    expect(page.get_by_test_id("preview-summary")).to_contain_text("126 slots requested: 126 free of conflicts")
    expect(page.locator(".fc-event.slot-preview").first).to_be_visible()
    page.get_by_test_id("create-slots").click()
    expect(page.get_by_test_id("slots-created")).to_contain_text("Created 126 slots")

    # the same again overlaps every one of them: shown before it is refused, nothing stored
    page.get_by_test_id("pattern-form-submit").click()
    expect(page.get_by_test_id("preview-summary")).to_contain_text("0 free of conflicts, 126 refused")
    expect(page.get_by_test_id("preview-conflicts")).to_contain_text("overlaps slot")
    shot(page, "schedule-conflicts")
    page.get_by_test_id("discard-preview").click()

    # the participant books the first slot while the researcher goes on
    participant = ParticipantRun(served, study_id)
    participant.start()

    # drag over the calendar late this afternoon, 16:00 to 17:00: six 10-minute slots, previewed, then created
    drag_on_calendar(page, first_start.date(), "16:00", "16:50")
    expect(page.get_by_test_id("preview-summary")).to_contain_text("6 slots requested: 6 free of conflicts")
    page.get_by_test_id("create-slots").click()
    expect(page.get_by_test_id("slots-created")).to_contain_text("Created 6 slots")
    researcher = served.api(email, password)
    slots = researcher.get(f"/studies/{study_id}/slots").raise_for_status().json()
    assert len(slots) == 132

    # bookings per slot: who booked and the appointment's status
    assert participant.booked.wait(30) and participant.error is None, participant.error
    page.reload()
    expect(page.get_by_test_id("bookings-table")).to_contain_text("Pat Participant")
    expect(page.get_by_test_id("bookings-table")).to_contain_text("booked")
    page.locator(".fc-event.slot-booked").first.click()
    expect(page.get_by_test_id("slot-bookings-table")).to_contain_text("pat@example.com")
    shot(page, "schedule-bookings")

    # on-the-fly participation opened and closed again; the live queue
    page.get_by_test_id("study-tab-queue").click()
    page.get_by_test_id("toggle-on-the-fly").click()
    expect(page.get_by_test_id("on-the-fly-state")).to_contain_text("Open")
    shot(page, "queue")
    page.get_by_test_id("toggle-on-the-fly").click()
    expect(page.get_by_test_id("on-the-fly-state")).to_contain_text("Closed")
    assert researcher.get(f"/studies/{study_id}").json()["on_the_fly_allowed"] is False

    # a colleague becomes a member; an unknown email is refused next to the field
    page.get_by_test_id("study-tab-members").click()
    fill(page, "member-form", "email", "nobody@example.com")
    page.get_by_test_id("member-form-submit").click()
    expect(page.get_by_test_id("error-email")).to_be_visible()
    fill(page, "member-form", "email", COLLEAGUE)
    page.get_by_test_id("member-form-submit").click()
    expect(page.get_by_test_id("members-table")).to_contain_text(COLLEAGUE)
    shot(page, "members")

    # live: the session appears once the participant begins
    page.get_by_test_id("dash-nav-live").click()
    wait_until(lambda: participant.session_id is not None or participant.error is not None, 100, "the participant to begin")
    assert participant.error is None, participant.error
    session_id = participant.session_id
    row = page.get_by_test_id(f"live-row-{session_id}")
    expect(row).to_contain_text("Pat Participant", timeout=15_000)
    expect(row).to_contain_text("with assist")
    # the health check runs every 10 s; a loaded machine may miss one connect to the bridge
    expect(page.get_by_test_id("health-row-1")).to_have_attribute("data-reachable", "true", timeout=25_000)

    # a second researcher sees none of it: not the study, not its sessions, not its slots
    outsider = served.api(OUTSIDER, PASSWORD)
    assert study_id not in [s["id"] for s in outsider.get("/studies", params={"include_past": True}).json()]
    assert outsider.get("/sessions", params={"status": "live"}).json() == []
    assert outsider.get(f"/studies/{study_id}/slots").status_code == 404  # as if it did not exist
    assert outsider.post(f"/sessions/{session_id}/watch").status_code in (403, 404)
    other = context.browser.new_context(viewport={"width": 1300, "height": 900}, bypass_csp=True)
    other_page = other.new_page()
    other_page.goto(f"{served.url}/#/login")
    other_page.get_by_test_id("email").fill(OUTSIDER)
    other_page.get_by_test_id("password").fill(PASSWORD)
    other_page.get_by_test_id("submit").click()
    other_page.get_by_test_id("dash-nav-live").click()
    expect(other_page.get_by_test_id("live-empty")).to_be_visible()
    other_page.get_by_test_id("dash-nav-studies").click()
    expect(other_page.get_by_test_id("studies-empty")).to_be_visible()
    other_page.goto(f"{served.url}/#/dash/study/{study_id}")
    # another researcher's study: the page says what it would for an id nobody has
    expect(other_page.get_by_test_id("error")).to_contain_text(f"study {study_id} not found")
    other.close()
    # the member does see it
    assert study_id in [s["id"] for s in served.api(COLLEAGUE, PASSWORD).get("/studies").json()]

    # watch it live: the camera feed shows frames and the pickups are counted
    page.get_by_test_id(f"watch-{session_id}").click()
    try:
        page.wait_for_function("Number(document.querySelector('[data-testid=watch-camera]')?.dataset.frames ?? 0) >= 3", timeout=60_000)
    except Exception:
        raise AssertionError(f"no camera frames in the watch view: {page.get_by_test_id('dash-content').inner_text()[:600]!r}; "
                             f"console: {console[-10:]}") from None
    expect(page.get_by_test_id("page-watch")).to_have_attribute("data-link", "live")
    wait_until(lambda: len(participant.captured) == 2 or participant.error is not None, 180, "the participant's two pickups")
    assert participant.error is None, participant.error
    expect(page.get_by_test_id("watch-grasps")).to_have_text("2", timeout=20_000)
    expect(page.get_by_test_id("watch-events")).to_contain_text("labelled: apple")
    shot(page, "watch")
    page.get_by_test_id("dash-nav-live").click()
    expect(page.get_by_test_id(f"grasps-{session_id}")).to_have_text("2")
    shot(page, "live")

    # end it with a reason
    page.get_by_test_id(f"end-{session_id}").click()
    fill(page, f"end-form-{session_id}", "reason", "walkthrough finished")
    page.get_by_test_id(f"end-form-{session_id}-submit").click()
    expect(page.get_by_test_id(f"live-row-{session_id}")).to_have_count(0)
    session = researcher.get(f"/sessions/{session_id}").json()
    assert session["status"] == "ended" and session["end_reason"] == "ended_by_researcher: walkthrough finished"
    participant.stop.set()
    participant.join(10)

    # export the dataset from the page and load it into another install with the CLI
    page.get_by_test_id("dash-nav-admin").click()
    page.get_by_test_id("export-study").select_option(str(study_id))
    with page.expect_download() as download:
        page.get_by_test_id("export-zip").click()
    archive = tmp_path / "dataset.zip"
    download.value.save_as(archive)
    expect(page.get_by_test_id("export-zip-done")).to_be_visible()
    shot(page, "exports")
    folder = tmp_path / "dataset"
    with zipfile.ZipFile(archive) as z:
        z.extractall(folder)
    manifest = next(folder.rglob("manifest.csv"))
    rows = manifest.read_text().strip().splitlines()
    assert rows[0].startswith("cloud,label") and sorted(r.split(",")[1] for r in rows[1:]) == ["apple", "orange"]
    other_install = tmp_path / "other-install"
    imported = subprocess.run([sys.executable, "-m", "crowdgrasp.cli", "dataset", "import", str(manifest.parent), "--data-dir", str(other_install)],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert imported.returncode == 0, imported.stderr[-2000:]
    assert re.search(r"imported 2 clouds", imported.stdout), imported.stdout + imported.stderr

    # an admin: users and roles (paged, searchable); a robot added, its credentials shown once
    page.get_by_test_id("logout").click()
    page.get_by_test_id("email").fill(ADMIN)
    page.get_by_test_id("password").fill(PASSWORD)
    page.get_by_test_id("submit").click()
    page.get_by_test_id("dash-nav-admin").click()
    page.get_by_test_id("admin-tab-users").click()
    expect(page.get_by_test_id("users-table")).to_contain_text("pat@example.com")
    page.get_by_test_id("users-search").fill("colleague")
    expect(page.locator("[data-testid^=users-row-]")).to_have_count(1)
    shot(page, "users")
    page.get_by_test_id("admin-tab-robots").click()
    fill(page, "robot-form", "name", "lab-pr2")
    fill(page, "robot-form", "bridge_url", "http://lab.example.org")
    page.get_by_test_id("robot-form-submit").click()
    expect(page.get_by_test_id("error-bridge_url")).to_be_visible()
    fill(page, "robot-form", "bridge_url", "wss://lab.example.org:9090")
    page.get_by_test_id("robot-form-submit").click()
    expect(page.get_by_test_id("robot-token")).not_to_be_empty()
    expect(page.get_by_test_id("robots-table")).to_contain_text("lab-pr2")
    shot(page, "robots")

    assert errors == [], errors
    context.close()
    print(f"dashboard walkthrough: {time.time() - started:.1f} s")
