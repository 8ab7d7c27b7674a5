"""The dashboard's Study report in a real browser against the real ``crowdgrasp serve``.

Two participants take on-the-fly sessions and the robot posts their grasp records through the API (with
placements and crowd labels, one of them HTML); the researcher curates the labels through the API; a
finished evaluation and the models a build would leave are written into the database (no worker runs
here). The page must show the API's figures, keep the HTML label as text (no dialog, no ``img``), and is
photographed (into docs/img/ with ``CROWDGRASP_DOCS_SCREENSHOTS=1``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import closing
from datetime import UTC, datetime, timedelta

import httpx
import pytest
from playwright.sync_api import Page, expect

from tests.conftest import REALDATA
from tests.e2e.conftest import ARTIFACTS, ROOT, LiveServer, _page

pytestmark = pytest.mark.slow

XSS = "<img src=x onerror=alert(1)>"
CLOUD = (REALDATA / "milk_color.pcd").read_bytes()
# per session: (label, picked up, placement hit or None when not placed)
SESSIONS: list[list[tuple[str | None, bool, bool | None]]] = [
    [("mug", True, True), ("Mug", True, True), ("mugs", True, False), ("coffee mug", False, None),
     ("bowl", True, True), ("bowl", True, None), (XSS, True, True)],
    [("mug", True, True), ("cup", True, False), ("bowls", True, True), ("Bowl", False, None), (XSS, True, False),
     (None, True, None)],
]
CURATION = {"mug": ["mug", "Mug", "mugs", "coffee mug", "cup"], "bowl": ["bowl", "bowls", "Bowl"], XSS: [XSS]}


def _client(url: str, email: str, password: str) -> httpx.Client:
    client = httpx.Client(base_url=f"{url}/api/v1", timeout=20)
    client.post("/auth/login", json={"email": email, "password": password}).raise_for_status()
    return client


def _participant(url: str, n: int) -> httpx.Client:
    client = httpx.Client(base_url=f"{url}/api/v1", timeout=20)
    client.post("/auth/register", json={"email": f"report-p{n}@example.org", "password": "participant-pw"}).raise_for_status()
    return client


def _upload(url: str, robot_token: str, label: str | None, success: bool, hit: bool | None) -> None:
    meta = {"captured_at": datetime.now(UTC).isoformat(), "raw_label": label, "success": success, "lift_height": 0.1,
            "sensor_frame": "head_mount_kinect_rgb_optical_frame", "arm": "right",
            "gripper_pose": {"frame": "base_link", "position": [0.6, -0.1, 0.8], "orientation": [0, 0.707, 0, 0.707]},
            "placement_section": None if hit is None else 2, "placement_hit": hit}
    httpx.post(f"{url}/api/v1/grasps", headers={"Authorization": f"Bearer {robot_token}"}, timeout=20,
               files={"cloud": ("cloud.pcd", CLOUD, "application/octet-stream")},
               data={"metadata": json.dumps(meta)}).raise_for_status()


def _as_if_built_and_evaluated(data_dir, study_id: int) -> None:  # noqa: ANN001
    """What a model build and an evaluation would leave (no worker runs in this test): two models of the mug,
    one of each other object, and a finished evaluation whose confusion matrix names the HTML label."""
    from sqlalchemy import select

    from backend.core.config import Settings
    from backend.core.db import session_scope, utcnow
    from backend.models import CanonicalObject, Job, JobKind, JobStatus, ObjectModelRow

    with session_scope(Settings(data_dir=data_dir).sqlalchemy_url) as db:
        objects = {o.name: o.id for o in db.scalars(select(CanonicalObject))}
        for name, count in (("mug", 2), ("bowl", 1), (XSS, 1)):
            for _ in range(count):
                db.add(ObjectModelRow(study_id=study_id, label=name, object_id=objects[name], blob_sha256="0" * 64,
                                      points=800, views=[], grasps=[], active=True))
        db.add(Job(kind=JobKind.evaluation, status=JobStatus.succeeded, progress=1.0, finished_at=utcnow(),
                   params={"study_id": study_id, "iterations": 3, "train_fraction": 0.5, "seed": 0},
                   result={"accuracy_mean": 0.8333, "accuracy_std": 0.0680,
                           "iterations": [{"accuracy": a} for a in (0.75, 0.8333, 0.9167)],
                           "confusion": {"labels": ["mug", "bowl", XSS], "predicted": ["mug", "bowl", XSS, "unknown"],
                                         "matrix": [[8, 1, 0, 0], [1, 5, 0, 0], [0, 0, 4, 2]]},
                           "models_per_object": 1.33}))


@pytest.fixture(scope="module")
def report_study(live_server: LiveServer) -> Iterator[tuple[int, httpx.Client]]:
    """A study with two on-the-fly sessions (one ended early, one run to its end), their records, curated labels,
    models and an evaluation; yields its id and the researcher's API client."""
    url = live_server.url
    admin_email, admin_password = "report-admin@e2e.test", "an-admin-password"
    subprocess.run([sys.executable, "-m", "crowdgrasp.cli", "users", "create", "--email", admin_email, "--password",
                    admin_password, "--role", "admin", "--data-dir", str(live_server.data_dir)], check=True, cwd=ROOT,
                   capture_output=True)
    with closing(_client(url, admin_email, admin_password)) as admin:
        robot = next(r for r in admin.get("/robots").raise_for_status().json() if r["kind"] == "sim")
        robot_token = admin.post(f"/robots/{robot['id']}/credentials").raise_for_status().json()["token"]
    researcher = _client(url, *live_server.researcher_login())
    now = datetime.now(UTC)
    study = researcher.post("/studies", json={
        "name": "Kitchen pickups", "description": "The study report", "start_date": (now - timedelta(days=1)).isoformat(),
        "end_date": (now + timedelta(days=7)).isoformat(), "session_minutes": 10, "on_the_fly_allowed": True}).raise_for_status().json()
    researcher.post(f"/studies/{study['id']}/conditions", json={"name": "teleop", "interface": "teleop",
                                                               "robot_id": robot["id"]}).raise_for_status()
    for n, records in enumerate(SESSIONS):
        with closing(_participant(url, n)) as participant:
            place = participant.post(f"/studies/{study['id']}/join").raise_for_status().json()
            assert place["status"] == "ready", place
            session = participant.post(f"/appointments/{place['appointment']['id']}/begin").raise_for_status().json()
            for label, success, hit in records:
                _upload(url, robot_token, label, success, hit)
            if n == 0:
                participant.post(f"/sessions/{session['session_id']}/end").raise_for_status()
                _lasted(live_server, session["session_id"], timedelta(minutes=6))
            else:
                _time_up(live_server, session["session_id"])
    for name, labels in CURATION.items():
        researcher.post(f"/studies/{study['id']}/labels/assign",
                        json={"raw_labels": labels, "new_object_name": name}).raise_for_status()
    _as_if_built_and_evaluated(live_server.data_dir, study["id"])
    yield study["id"], researcher
    researcher.close()


def _lasted(live_server: LiveServer, session_id: int, length: timedelta) -> None:
    """Move an ended session's start back so it lasted minutes, as a person's does (the test's took seconds)."""
    from backend.core.config import Settings
    from backend.core.db import session_scope
    from backend.models import RobotSession

    with session_scope(Settings(data_dir=live_server.data_dir).sqlalchemy_url) as db:
        row = db.get(RobotSession, session_id)
        assert row is not None and row.ended_at is not None
        row.started_at = row.ended_at - length


def _time_up(live_server: LiveServer, session_id: int) -> None:
    """Make the session one that began its full ten minutes ago: the server's reaper (every 0.5 s here) ends
    it as time up."""
    from backend.core.config import Settings
    from backend.core.db import session_scope, utcnow
    from backend.models import RobotSession, SessionStatus

    url = Settings(data_dir=live_server.data_dir).sqlalchemy_url
    with session_scope(url) as db:
        row = db.get(RobotSession, session_id)
        assert row is not None
        row.ends_at = utcnow()
        row.started_at = row.ends_at - timedelta(minutes=10)
    deadline = time.time() + 15
    while time.time() < deadline:
        with session_scope(url) as db:
            row = db.get(RobotSession, session_id)
            if row is not None and row.status == SessionStatus.ended:
                return
        time.sleep(0.3)
    raise AssertionError(f"session {session_id} was not ended when its time was up")


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{value * 100:.1f}%"


def _fixed(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _shot(page: Page, name: str) -> None:
    directory = ROOT / "docs" / "img" if os.environ.get("CROWDGRASP_DOCS_SCREENSHOTS") == "1" else ARTIFACTS
    directory.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(directory / f"{name}.png"), full_page=True)


def test_the_report_page_shows_the_apis_figures_and_keeps_crowd_text_as_text(
        browser, live_server: LiveServer, report_study: tuple[int, httpx.Client]) -> None:  # noqa: ANN001
    study_id, researcher = report_study
    r = researcher.get(f"/studies/{study_id}/report").raise_for_status().json()
    records = [rec for s in SESSIONS for rec in s]
    # the figures follow from what the sessions did
    assert r["participants"] == 2 and r["grasps"]["total"] == len(records)
    assert (r["sessions"]["completed"], r["sessions"]["ended_early"], r["sessions"]["running"]) == (1, 1, 0)
    assert r["grasps"]["placement_attempts"] == sum(hit is not None for *_, hit in records)
    assert r["labels"]["objects"] == len(CURATION) and r["evaluation"]["iterations"] == 3
    assert r["sessions"]["hours"] == pytest.approx(16 / 60, abs=0.01)  # 6 minutes, then 10
    assert r["grasps"]["per_hour"] == pytest.approx(len(records) / r["sessions"]["hours"])

    dialogs: list[str] = []
    for page in _page(browser, 1360, 900):
        page.on("dialog", lambda dialog: (dialogs.append(dialog.message), dialog.dismiss()))
        page.goto(f"{live_server.url}/#/login")
        email, password = live_server.researcher_login()
        page.get_by_test_id("email").fill(email)
        page.get_by_test_id("password").fill(password)
        page.get_by_test_id("submit").click()
        expect(page.get_by_test_id("dashboard")).to_be_visible()
        # from the study's page, its link opens the report
        page.goto(f"{live_server.url}/#/dash/study/{study_id}")
        page.get_by_test_id("study-report-link").click()
        expect(page.get_by_test_id("page-report")).to_be_visible()
        expect(page.get_by_test_id("report-headline")).to_be_visible()

        s, g, labels, e = r["sessions"], r["grasps"], r["labels"], r["evaluation"]
        shown = {
            "participants": str(r["participants"]), "sessions": str(s["total"]), "hours": _fixed(s["hours"], 2),
            "grasps": str(g["total"]), "per-hour": _fixed(g["per_hour"], 1), "success": _pct(g["success_rate"]),
            "placement": _pct(g["placement_hit_rate"]),
            "agreement": f"{_pct(labels['agreement_before'])} → {_pct(labels['agreement_after'])}",
            "models-per-object": _fixed(r["models_per_object"], 2),
            "accuracy": f"{_pct(e['accuracy_mean'])} ± {_pct(e['accuracy_std'])}",
        }
        for testid, text in shown.items():
            expect(page.get_by_test_id(f"report-{testid}-value")).to_have_text(text)
        expect(page.get_by_test_id("report-sessions")).to_contain_text(
            f"{s['completed']} completed · {s['ended_early']} ended early · {s['running']} running")
        expect(page.get_by_test_id("report-placement")).to_contain_text(
            f"{g['placement_hits']} of {g['placement_attempts']} placements")

        rows = page.get_by_test_id("report-objects-table").locator("tbody tr")
        expect(rows).to_have_count(len(r["objects"]))
        for i, o in enumerate(r["objects"]):
            cells = page.get_by_test_id(f"report-objects-row-{i}").locator("td")
            expect(cells.nth(0)).to_have_text(o["name"])  # the HTML object name too: as text
            expect(cells.nth(1)).to_have_text(str(o["records"]))
            expect(cells.nth(5)).to_have_text(str(o["models"]))
            expect(cells.nth(6)).to_have_text(_pct(o["agreement_before"]))
            expect(cells.nth(7)).to_have_text(_pct(o["agreement"]))
        assert XSS in [o["name"] for o in r["objects"]]

        for testid in ("rates-chart", "object-agreement-chart", "confusion-chart"):
            expect(page.get_by_test_id(testid)).to_be_visible()
        page.get_by_test_id("report-confusion-table").locator("xpath=..").locator("summary").click()
        xss_row = e["confusion"]["labels"].index(XSS)
        expect(page.get_by_test_id(f"report-confusion-row-{xss_row}").locator("th")).to_have_text(XSS)
        expect(page.get_by_test_id(f"report-confusion-row-{xss_row}").locator("td")).to_have_text(
            [str(n) for n in e["confusion"]["matrix"][xss_row]])
        # the HTML label became no element and ran nothing
        assert page.evaluate("document.querySelectorAll('img').length") == 0
        assert dialogs == []
        page.get_by_test_id("report-confusion-table").locator("xpath=..").locator("summary").click()
        _shot(page, "dashboard-study-report")

        # the first page offers the report too
        page.get_by_test_id("dash-nav-home").click()
        page.get_by_test_id("home-task-report").click()
        expect(page.get_by_test_id("page-report")).to_be_visible()
        expect(page.get_by_test_id("report-participants-value")).to_have_text(str(r["participants"]))
    assert dialogs == []
