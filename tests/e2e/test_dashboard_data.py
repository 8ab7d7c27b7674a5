"""The researcher dashboard's data pages in a real browser against the real ``crowdgrasp serve`` and its worker.

Real Kinect views (``mosd_dev``) are imported into the server's data dir with ``crowdgrasp dataset import
--study``; a researcher then relabels two records onto one object, builds models with the progress bar,
judges merges and retrains the classifier, runs an evaluation and reads its confusion matrix, and
recognises an uploaded cloud. Crowd-written text (a label and a display name that are HTML) must show as
text everywhere, charts included: no dialog, no ``img`` element. Every page is photographed (into docs/img/
with ``CROWDGRASP_DOCS_SCREENSHOTS=1``).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Page, expect

from tests.conftest import REALDATA, stop_process
from tests.e2e.conftest import ARTIFACTS, GL_ARGS, ROOT, _launch, _page, free_port
from worker.perception.io import read_cloud

pytestmark = pytest.mark.slow

MOSD = REALDATA / "mosd_dev"
DOCS_IMG = ROOT / "docs" / "img"
XSS = "<img src=x onerror=alert(1)>"
XSS_NAME = '<img src=y onerror="alert(2)">'
DIALOGS: list[str] = []  # messages of every dialog the researcher's page opened (none may)
# the Kinect's optical frame (y down, z forward) looking down at the table: "up" in every view's frame,
# so the views register upright and their merge verdicts retrain the classifier
UP = "0 -0.7071 -0.7071"
# object -> the labels its imported views carry (views taken in manifest order)
VIEWS: dict[str, list[str]] = {
    "cookie_tin": ["cookie_tin"] * 3,
    "pringles_can": ["pringles_can"] * 3,
    "white_bowl": ["white_bowl"] * 3,
    "toffifee_box": ["toffee box", "Toffifee boxes"],  # two spellings the researcher puts onto one object
    "teekanne_tea_box": [XSS, XSS],
}


@dataclass
class DataServer:
    url: str
    data_dir: Path
    study_id: int
    email: str
    password: str
    api: httpx.Client
    dataset: Path


def _grasp_pose(cloud_path: Path) -> str:
    """A grasp from above: 0.02 m over the cloud's highest point along UP, the tool's x axis pointing down."""
    import numpy as np

    points = read_cloud(cloud_path).points
    up = np.array([float(v) for v in UP.split()])
    up /= np.linalg.norm(up)
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    height = float((points @ up).max() - centre @ up)
    position = centre + up * (height + 0.02)
    # the rotation taking the tool's x axis onto -up, as a quaternion (x, y, z, w)
    axis = np.cross([1.0, 0.0, 0.0], -up)
    quaternion = np.append(axis, 1.0 + float(-up[0]))
    quaternion /= np.linalg.norm(quaternion)
    return json.dumps({"frame": "camera_optical", "position": position.tolist(), "orientation": quaternion.tolist()})


def _dataset(directory: Path) -> Path:
    rows = list(csv.DictReader((MOSD / "manifest.csv").open()))
    (directory / "clouds").mkdir(parents=True)
    out = []
    for obj, labels in VIEWS.items():
        clouds = [r["cloud"] for r in rows if r["label"] == obj][: len(labels)]
        for cloud, label in zip(clouds, labels, strict=True):
            shutil.copy(MOSD / cloud, directory / cloud)
            out.append({"cloud": cloud, "label": label, "grasp_pose": _grasp_pose(MOSD / cloud), "up": UP})
    with (directory / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["cloud", "label", "grasp_pose", "up"])
        writer.writeheader()
        writer.writerows(out)
    return directory


def _as_if_grasped_by_the_robot(data_dir: Path) -> None:
    """Give the first imported record what a bridge's record carries and an import cannot: finger forces
    around the grasp (the recorder's ``{finger: [[t, N], …]}``), a lift height and a placement."""
    import numpy as np
    from sqlalchemy import select

    from backend.core.config import Settings
    from backend.core.db import session_scope
    from backend.models import Grasp

    t = np.round(np.linspace(-0.4, 1.6, 41), 3)
    squeeze = np.clip((t - 0.1) / 0.25, 0, 1)  # the pads close on the tin from 0.1 s, full grip by 0.35 s
    forces = {finger: [[float(a), round(float(f), 2)] for a, f in zip(t, peak * squeeze + 0.4 * np.sin(7 * t + phase) * squeeze, strict=True)]
              for finger, peak, phase in (("left", 24.0, 0.0), ("right", 21.5, 1.3))}
    with session_scope(Settings(data_dir=data_dir).sqlalchemy_url) as db:
        grasp = db.scalars(select(Grasp).order_by(Grasp.id)).first()
        assert grasp is not None and grasp.raw_label == "cookie_tin"
        grasp.finger_forces, grasp.lift_height, grasp.placement_section, grasp.placement_hit = forces, 0.12, 3, True


@pytest.fixture(scope="module")
def data_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DataServer]:
    """``crowdgrasp serve`` with its Celery worker, a researcher's study and the imported views in it."""
    data_dir = tmp_path_factory.mktemp("dash-data")
    port = free_port()
    log = open(data_dir / "serve.log", "wb")
    env = {**os.environ}
    server = subprocess.Popen(
        [sys.executable, "-m", "crowdgrasp.cli", "serve", "--port", str(port), "--data-dir", str(data_dir), "--no-bridge"],
        stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 90
        while True:
            if server.poll() is not None:
                raise RuntimeError(f"crowdgrasp serve exited: {(data_dir / 'serve.log').read_text()[-3000:]}")
            try:
                health = httpx.get(f"{url}/api/v1/health?workers=true", timeout=8).json()
                if health.get("workers") == "ok":
                    break
            except (httpx.HTTPError, ValueError):
                pass
            if time.time() > deadline:
                raise RuntimeError("crowdgrasp serve and its worker did not come up within 90 s")
            time.sleep(0.5)
        email, password = (data_dir / "researcher-login.txt").read_text().split()
        api = httpx.Client(base_url=f"{url}/api/v1", timeout=20)
        api.post("/auth/login", json={"email": email, "password": password}).raise_for_status()
        api.patch("/users/me", json={"display_name": XSS_NAME}).raise_for_status()
        now = datetime.now(UTC)
        study = api.post("/studies", json={
            "name": "Kitchen objects", "description": "Dashboard data pages", "start_date": (now - timedelta(days=1)).isoformat(),
            "end_date": (now + timedelta(days=30)).isoformat(), "session_minutes": 10}).raise_for_status().json()
        dataset = _dataset(data_dir / "dataset")
        imported = subprocess.run(
            [sys.executable, "-m", "crowdgrasp.cli", "dataset", "import", str(dataset), "--study", str(study["id"]),
             "--data-dir", str(data_dir)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
        assert imported.returncode == 0, imported.stderr
        assert f"imported {sum(len(v) for v in VIEWS.values())} clouds" in imported.stdout
        _as_if_grasped_by_the_robot(data_dir)
        yield DataServer(url, data_dir, study["id"], email, password, api, dataset)
        api.close()
    finally:
        stop_process(server, timeout=20)
        log.close()


@pytest.fixture(scope="module")
def gl_browser() -> Iterator[object]:
    yield from _launch(GL_ARGS)


@pytest.fixture
def researcher(gl_browser, data_server: DataServer) -> Iterator[Page]:  # noqa: ANN001
    """A logged-in researcher's page that records every dialog (none may open)."""
    for page in _page(gl_browser, 1360, 900):
        DIALOGS.clear()
        page.on("dialog", lambda dialog: (DIALOGS.append(dialog.message), dialog.dismiss()))
        page.goto(f"{data_server.url}/#/login")
        page.get_by_test_id("email").fill(data_server.email)
        page.get_by_test_id("password").fill(data_server.password)
        page.get_by_test_id("submit").click()
        expect(page.get_by_test_id("dashboard")).to_be_visible()
        page.evaluate(f"localStorage.setItem('crowdgrasp.dash.study', '{data_server.study_id}')")
        yield page
        assert DIALOGS == []


def _open(page: Page, hash_: str, testid: str) -> None:
    page.goto(f"{page.url.split('#')[0]}#{hash_}")
    expect(page.get_by_test_id(testid)).to_be_visible()


def _no_markup_ran(page: Page) -> None:
    """Nothing crowd-written became markup: no img element anywhere, no dialog so far."""
    assert page.evaluate("document.querySelectorAll('img').length") == 0
    assert DIALOGS == []


def _shot(page: Page, name: str) -> None:
    """A full-page screenshot into test-artifacts/, or with CROWDGRASP_DOCS_SCREENSHOTS=1 into docs/img/
    (the pictures docs/researcher-dashboard.md shows), so that a test run leaves the checkout as it was."""
    directory = DOCS_IMG if os.environ.get("CROWDGRASP_DOCS_SCREENSHOTS") == "1" else ARTIFACTS
    directory.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(directory / f"dashboard-data-{name}.png"), full_page=True)


def _wait_for_cloud(page: Page, viewer_testid: str) -> None:
    expect(page.get_by_test_id(viewer_testid)).to_have_attribute("data-points", _positive())


def _positive():  # noqa: ANN202
    import re

    return re.compile(r"^[1-9]\d*$")


def _hover_chart(page: Page, testid: str, fractions: list[tuple[float, float]]) -> str:
    """Move the mouse over points of a chart and return the tooltip text seen (ECharts' HTML tooltip)."""
    box = page.get_by_test_id(testid).bounding_box()
    assert box is not None
    seen = []
    for fx, fy in fractions:
        page.mouse.move(box["x"] + box["width"] * fx, box["y"] + box["height"] * fy)
        page.wait_for_timeout(150)
        seen.append(page.get_by_test_id(testid).evaluate(
            "el => [...el.querySelectorAll('div')].filter(d => d.style.position === 'absolute' && d.style.display !== 'none')"
            ".map(d => d.textContent).join(' | ')"))
    return " ".join(seen)


def test_crowd_text_stays_text_in_tables_and_curation(researcher: Page, data_server: DataServer, gl_browser) -> None:  # noqa: ANN001
    page = researcher
    _open(page, "/dash/grasps", "grasps-table")
    expect(page.get_by_test_id("grasps-total")).to_have_text("13 records")
    expect(page.get_by_test_id("grasps-table").get_by_text(XSS, exact=True).first).to_be_visible()
    expect(page.get_by_test_id("who")).to_have_text(XSS_NAME)  # the display name in the page's own header
    page.get_by_test_id("field-label").fill(XSS)
    expect(page.get_by_test_id("grasps-total")).to_have_text("2 records")
    _no_markup_ran(page)

    record = page.get_by_test_id("grasps-table").locator("a[data-testid^=grasp-link-]").first
    record.click()
    expect(page.get_by_test_id("grasp-raw-label")).to_have_text(XSS)
    _wait_for_cloud(page, "grasp-viewer")
    expect(page.get_by_test_id("grasp-viewer")).to_have_attribute("data-grippers", "1")
    _no_markup_ran(page)

    _open(page, "/dash/labels", "labels-table")
    expect(page.get_by_test_id("labels-table").get_by_text(XSS, exact=True)).to_be_visible()
    _no_markup_ran(page)

    # the display name in a table: an admin's list of users
    subprocess.run([sys.executable, "-m", "crowdgrasp.cli", "users", "create", "--email", "admin@dash.test", "--password",
                    "an-admin-password", "--role", "admin", "--data-dir", str(data_server.data_dir)],
                   check=True, cwd=ROOT, capture_output=True, timeout=60)
    for admin in _page(gl_browser, 1360, 900):
        admin.on("dialog", lambda dialog: (DIALOGS.append(dialog.message), dialog.dismiss()))
        admin.goto(f"{data_server.url}/#/login")
        admin.get_by_test_id("email").fill("admin@dash.test")
        admin.get_by_test_id("password").fill("an-admin-password")
        admin.get_by_test_id("submit").click()
        expect(admin.get_by_test_id("dashboard")).to_be_visible()
        _open(admin, "/dash/admin/users", "users-table")
        expect(admin.get_by_test_id("users-table").get_by_text(XSS_NAME, exact=True)).to_be_visible()
        _no_markup_ran(admin)


def test_researcher_curates_builds_judges_evaluates_and_recognises(researcher: Page, data_server: DataServer) -> None:
    page = researcher
    study = data_server.study_id

    # records: the table pages on the server, a record shows its cloud with the gripper
    _open(page, "/dash/grasps", "grasps-table")
    expect(page.get_by_test_id("grasps-total")).to_have_text("13 records")
    page.get_by_test_id("field-label").fill("white_bowl")
    expect(page.get_by_test_id("grasps-total")).to_have_text("3 records")
    page.get_by_test_id("field-label").fill("")
    expect(page.get_by_test_id("grasps-total")).to_have_text("13 records")
    tomorrow = (datetime.now() + timedelta(days=1)).strftime("%Y-%m-%d")
    page.get_by_test_id("field-since").fill(tomorrow)
    expect(page.get_by_test_id("grasps-total")).to_have_text("0 records")
    page.get_by_test_id("field-since").fill("")
    page.get_by_test_id("field-until").fill(tomorrow)
    expect(page.get_by_test_id("grasps-total")).to_have_text("13 records")
    _shot(page, "grasps")
    page.get_by_test_id("grasps-table").locator("a[data-testid^=grasp-link-]").last.click()
    _wait_for_cloud(page, "grasp-viewer")
    expect(page.get_by_test_id("force-chart")).to_be_visible()
    expect(page.get_by_test_id("grasp-facts")).to_contain_text("section 3, hit the highlighted one")
    _shot(page, "grasp")

    # labels: tick the two spellings and put them onto one new object
    _open(page, "/dash/labels", "labels-table")
    for label in ("toffee box", "Toffifee boxes"):
        page.locator(f"tr[data-label='{label}'] input[type=checkbox]").check()
    expect(page.get_by_test_id("labels-ticked")).to_have_text("2 labels ticked")
    page.get_by_test_id("field-new_object_name").fill("Toffifee")
    _shot(page, "labels")
    page.get_by_test_id("labels-assign").click()
    expect(page.get_by_test_id("labels-assigned")).to_contain_text("2 records now map to Toffifee")
    toffifee = next(o for o in data_server.api.get(f"/objects?study_id={study}").json() if o["name"] == "Toffifee")
    mapped = data_server.api.get(f"/grasps?study_id={study}&object_id={toffifee['id']}").json()
    assert sorted(g["raw_label"] for g in mapped["items"]) == ["Toffifee boxes", "toffee box"]
    expect(page.get_by_test_id("agreement-table")).to_contain_text("Toffifee")
    expect(page.get_by_test_id("agreement-chart")).to_be_visible()
    _no_markup_ran(page)

    # models: a build with its progress bar, then the models with their grasps
    _open(page, "/dash/models", "page-models")
    page.get_by_test_id("field-mode").select_option("full")
    page.get_by_test_id("build-start").click()
    expect(page.get_by_test_id("build-progress")).to_be_visible()
    expect(page.get_by_test_id("build-summary")).to_be_visible(timeout=120_000)
    expect(page.get_by_test_id("build-progress")).to_have_attribute("data-status", "succeeded")
    expect(page.get_by_test_id("models-table")).to_contain_text("Toffifee")
    _wait_for_cloud(page, "model-viewer")
    expect(page.get_by_test_id("model-viewer")).to_have_attribute("data-highlighted", "1")
    # the model merged from most views, with every view's grasp carried onto it
    merged = max(data_server.api.get(f"/models?study_id={study}").json(), key=lambda m: len(m["views"]))
    page.get_by_test_id(f"model-open-{merged['id']}").click()
    expect(page.get_by_test_id("model-title")).to_contain_text(f"Model #{merged['id']}")
    expect(page.get_by_test_id("model-viewer")).to_have_attribute("data-grippers", str(len(merged["grasps"])))
    _wait_for_cloud(page, "model-viewer")
    _shot(page, "models")

    # merges: judge three with the keys, then retrain from the verdicts
    _open(page, "/dash/merges", "page-merges")
    expect(page.get_by_test_id("merge-label")).to_be_visible()
    _wait_for_cloud(page, "merge-viewer")
    expect(page.get_by_test_id("classifier-rules")).to_contain_text("then merge")
    _shot(page, "merges")
    # a slip of the key is taken back: the candidate is pending again and shown again
    first = page.get_by_test_id("merge-label").text_content()
    page.keyboard.press("m")
    expect(page.get_by_test_id("merge-last-verdict")).to_contain_text("saved")
    page.keyboard.press("u")
    expect(page.get_by_test_id("merge-last-verdict")).to_contain_text("taken back")
    expect(page.get_by_test_id("merge-label")).to_have_text(first or "")
    assert data_server.api.get(f"/merges?study_id={study}&verdict=judged").json()["total"] == 0
    judged = 0
    for key in ("m", "r", "s"):
        first = page.get_by_test_id("merge-label").text_content() or ""
        page.keyboard.press(key)
        expect(page.get_by_test_id("merge-last-verdict")).to_contain_text("saved" if key != "s" else "skipped")
        judged += key != "s"
        # a judged candidate gives way to the next one, or to "none left" (pruned builds keep few candidates);
        # a skipped one may come round again when it is the only one left
        none_left = page.get_by_test_id("merge-none")
        next_one = page.get_by_test_id("merge-label") if key == "s" else \
            page.get_by_test_id("merge-label").filter(has_not_text=first)
        expect(none_left.or_(next_one)).to_be_visible()
        if none_left.count():
            break
    verdicts = data_server.api.get(f"/merges?study_id={study}&verdict=judged").json()
    assert verdicts["total"] == judged >= 1
    page.get_by_test_id("field-max_fpr").fill("1")
    page.get_by_test_id("retrain").click()
    expect(page.get_by_test_id("retrain-figures")).to_be_visible(timeout=120_000)
    expect(page.get_by_test_id("retrain-accuracy")).to_have_text(_percent())
    expect(page.get_by_test_id("classifier-rules")).to_contain_text("then merge")
    _shot(page, "merge-classifier")
    page.get_by_test_id("classifier-activate-default").click()
    expect(page.get_by_test_id("classifier-active")).to_have_text("Model builds use the shipped tree.")
    assert data_server.api.get("/merge-classifiers").json()["active_id"] is None

    # evaluation: accuracy per iteration and the confusion matrix, crowd labels on its axis and tooltip
    _open(page, "/dash/evaluations", "page-evaluations")
    page.get_by_test_id("field-iterations").fill("2")
    page.get_by_test_id("evaluation-start").click()
    expect(page.get_by_test_id("evaluation-accuracy")).to_be_visible(timeout=150_000)
    expect(page.get_by_test_id("confusion-chart")).to_be_visible()
    expect(page.get_by_test_id("accuracy-chart")).to_be_visible()
    job_id = int(page.url.rsplit("/", 1)[1])
    result = data_server.api.get(f"/evaluations/{job_id}").json()["result"]
    labels = result["confusion"]["labels"]
    assert XSS in labels and "Toffifee" in labels
    expect(page.get_by_test_id("evaluation-accuracy")).to_have_text(
        f"{100 * result['accuracy_mean']:.1f}% ± {100 * result['accuracy_std']:.1f}%")
    row = labels.index(XSS)
    page.get_by_test_id("confusion-table").locator("xpath=..").locator("summary").click()
    expect(page.get_by_test_id(f"confusion-row-{row}").locator("th")).to_have_text(XSS)
    # hover along the XSS label's row of the heatmap: its tooltip names it, as text
    grid_top, grid_bottom = 20, page.get_by_test_id("confusion-chart").bounding_box()["height"] - 110
    height = page.get_by_test_id("confusion-chart").bounding_box()["height"]
    fy = (grid_top + (row + 0.5) * (grid_bottom - grid_top) / len(labels)) / height
    tooltip = _hover_chart(page, "confusion-chart", [(x, fy) for x in (0.2, 0.35, 0.5, 0.65, 0.8)])
    assert XSS in tooltip
    _no_markup_ran(page)
    _shot(page, "evaluation")

    # recognition: upload a held-back view and see the answer with the model's grasps on the cloud
    held_back = MOSD / "clouds" / "cookie_tin_09.pcd"
    _open(page, "/dash/recognize", "page-recognize")
    page.get_by_test_id("field-cloud").set_input_files(str(held_back))
    page.get_by_test_id("recognize-upload").click()
    expect(page.get_by_test_id("recognize-label")).to_have_text("cookie_tin", timeout=60_000)
    expect(page.get_by_test_id("candidates-row-0")).to_contain_text("cookie_tin")
    _wait_for_cloud(page, "recognize-viewer")
    assert int(page.get_by_test_id("recognize-viewer").get_attribute("data-grippers") or 0) >= 1
    _shot(page, "recognize")
    _no_markup_ran(page)


def _percent():  # noqa: ANN202
    import re

    return re.compile(r"^\d+(\.\d)?%$")
