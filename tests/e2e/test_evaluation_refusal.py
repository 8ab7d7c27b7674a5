"""Evaluations that refuse to guess, and the recognition candidates, in a real browser against ``crowdgrasp serve``.

A study with one record per object: the Evaluation page's run is refused by the API (409), and the page says
which objects have too few records instead of showing 0.0% ± 0.0%. Evaluation jobs as the worker leaves them
(refused; an old one with no test view; one that left an object out) are written into the database (no
worker runs here) and opened; the study report shows why it has no accuracy. The Recognition page shows an
answer of the real recogniser whose first registrations scored low (the retry path): each model once.
Every page is photographed into test-artifacts/ (docs/img/ with ``CROWDGRASP_DOCS_SCREENSHOTS=1``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from datetime import timedelta

import pytest
from playwright.sync_api import Page, expect

from tests.conftest import REALDATA
from tests.e2e.conftest import ARTIFACTS, GL_ARGS, ROOT, LiveServer, _launch, _page

pytestmark = pytest.mark.slow

CLOUDS = REALDATA / "mosd_dev" / "clouds"
XSS = "<img src=x onerror=alert(1)>"
LEFT_OUT = [{"object": "white_bowl", "views": 1, "needed": 2, "reason": "white_bowl has 1 record, needs at least 2"},
            {"object": XSS, "views": 1, "needed": 2, "reason": f"{XSS} has 1 record, needs at least 2"}]
REFUSED = ("nothing to evaluate: every object needs at least 2 records (one to train on, one to test), and none has "
           "that many: " + "; ".join(o["reason"] for o in LEFT_OUT))


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    """Chromium with software WebGL, for the Recognition page's cloud viewer (one browser per module)."""
    yield from _launch(GL_ARGS)


def _shot(page: Page, name: str) -> None:
    directory = ROOT / "docs" / "img" if os.environ.get("CROWDGRASP_DOCS_SCREENSHOTS") == "1" else ARTIFACTS
    directory.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(directory / f"{name}.png"), full_page=True)


def _settings(live_server: LiveServer):  # noqa: ANN202
    from backend.core.config import Settings

    return Settings(data_dir=live_server.data_dir)


def _write(live_server: LiveServer, rows: list) -> list[int]:
    from backend.core.db import session_scope

    with session_scope(_settings(live_server).sqlalchemy_url) as db:
        db.add_all(rows)
        db.flush()
        return [row.id for row in rows]


@pytest.fixture(scope="module")
def study(live_server: LiveServer) -> int:
    """A study with one labelled record of a successful pickup per object (and the robot that made them)."""
    from sqlalchemy import select

    from backend.core.db import session_scope, utcnow
    from backend.models import Grasp, Robot, Study, User

    with session_scope(_settings(live_server).sqlalchemy_url) as db:
        email = live_server.researcher_login()[0]
        owner = db.scalars(select(User).where(User.email == email)).one()
        robot = db.scalars(select(Robot)).first()
        assert robot is not None
        row = Study(name="One of each", description="one record per object", owner_id=owner.id,
                    start_date=utcnow() - timedelta(days=1), end_date=utcnow() + timedelta(days=7))
        db.add(row)
        db.flush()
        for label in ("cookie_tin", "white_bowl", XSS):
            db.add(Grasp(study_id=row.id, robot_id=robot.id, source="import", captured_at=utcnow(), raw_label=label,
                         cloud_sha256="0" * 64, cloud_format="pcd", cloud_points=10, cloud_has_color=True, success=True,
                         extra={}))
        return row.id


@pytest.fixture
def researcher(browser, live_server: LiveServer, study: int) -> Iterator[Page]:  # noqa: ANN001
    dialogs: list[str] = []
    for page in _page(browser, 1360, 900):
        page.on("dialog", lambda dialog: (dialogs.append(dialog.message), dialog.dismiss()))
        page.goto(f"{live_server.url}/#/login")
        email, password = live_server.researcher_login()
        page.get_by_test_id("email").fill(email)
        page.get_by_test_id("password").fill(password)
        page.get_by_test_id("submit").click()
        expect(page.get_by_test_id("dashboard")).to_be_visible()
        page.evaluate(f"localStorage.setItem('crowdgrasp.dash.study', '{study}')")
        yield page
        assert page.evaluate("document.querySelectorAll('img').length") == 0
    assert dialogs == []


def _evaluation(study: int, status, result: dict, error: str | None = None, hours_ago: float = 0):  # noqa: ANN001, ANN202
    from backend.core.db import utcnow
    from backend.models import Job, JobKind

    return Job(kind=JobKind.evaluation, status=status, progress=1.0, finished_at=utcnow() - timedelta(hours=hours_ago),
               params={"study_id": study, "iterations": 2, "train_fraction": 0.5, "seed": 0}, result=result, error=error,
               message=f"refused: {error}" if error else "")


def test_a_run_with_one_record_per_object_is_refused_with_the_objects_named(researcher: Page, live_server: LiveServer,
                                                                             study: int) -> None:
    page = researcher
    page.goto(f"{live_server.url}/#/dash/evaluations")
    expect(page.get_by_test_id("page-evaluations")).to_be_visible()
    page.get_by_test_id("evaluation-start").click()
    card = page.get_by_test_id("evaluation-refused")
    expect(card).to_be_visible()
    expect(card.locator("h2")).to_have_text("Nothing to evaluate yet")
    reason = page.get_by_test_id("evaluation-refused-reason")
    for name in ("cookie_tin", "white_bowl", XSS):
        expect(reason).to_contain_text(f"{name} has 1 record, needs at least 2")
    expect(page.get_by_test_id("evaluation-accuracy")).to_have_count(0)
    assert "0.0%" not in page.get_by_test_id("page-evaluations").inner_text()
    _shot(page, "dashboard-evaluation-refused")


def test_evaluation_jobs_say_why_they_have_no_accuracy(researcher: Page, live_server: LiveServer, study: int) -> None:
    from backend.models import JobStatus

    page = researcher
    legacy, refused = _write(live_server, [
        _evaluation(study, JobStatus.succeeded, hours_ago=2, result={
            "accuracy_mean": 0.0, "accuracy_std": 0.0, "iterations": [{"accuracy": 0.0, "test_views": 0}] * 2,
            "confusion": {"labels": [], "predicted": [], "matrix": []}, "timing": {}}),
        _evaluation(study, JobStatus.failed, error=REFUSED, result={"refused": REFUSED, "test_views": 0, "left_out": LEFT_OUT}),
    ])
    page.goto(f"{live_server.url}/#/dash/evaluations/{refused}")
    card = page.get_by_test_id("evaluation-refused")
    expect(card.locator("h2")).to_have_text(f"Evaluation #{refused} was refused")
    expect(page.get_by_test_id("evaluation-refused-reason")).to_have_text(REFUSED)
    rows = page.get_by_test_id("evaluation-left-out-table").locator("tbody tr")
    expect(rows).to_have_count(2)
    expect(page.get_by_test_id("evaluation-left-out-row-1").locator("td").first).to_have_text(XSS)  # as text
    _shot(page, "dashboard-evaluation-refused-job")

    page.goto(f"{live_server.url}/#/dash/evaluations/{legacy}")
    page.reload()
    expect(page.get_by_test_id("evaluation-refused").locator("h2")).to_have_text(f"Evaluation #{legacy} has no accuracy")
    expect(page.get_by_test_id("evaluation-accuracy")).to_have_count(0)

    # the report: the latest evaluation was refused, so no accuracy, and why
    page.goto(f"{live_server.url}/#/dash/report/{study}")
    expect(page.get_by_test_id("report-accuracy-value")).to_have_text("–")
    expect(page.get_by_test_id("report-evaluation-reason")).to_have_text(f"evaluation #{refused} was refused: {REFUSED}")
    expect(page.get_by_test_id("report-left-out-table").locator("tbody tr")).to_have_count(2)
    expect(page.get_by_test_id("confusion-chart")).to_have_count(0)
    _shot(page, "dashboard-study-report-refused")


def test_an_evaluation_that_left_objects_out_names_them(researcher: Page, live_server: LiveServer, study: int) -> None:
    from backend.models import JobStatus

    page = researcher
    (done,) = _write(live_server, [_evaluation(study, JobStatus.succeeded, result={
        "accuracy_mean": 0.75, "accuracy_std": 0.25, "test_views": 4,
        "iterations": [{"accuracy": 0.5, "test_views": 2}, {"accuracy": 1.0, "test_views": 2}],
        "confusion": {"labels": ["cookie_tin"], "predicted": ["cookie_tin", "unknown"], "matrix": [[3, 1]]},
        "left_out": LEFT_OUT, "timing": {"build_s": 1.5, "recognize_ms_p50": 300, "recognize_ms_p95": 420}})])
    page.goto(f"{live_server.url}/#/dash/evaluations/{done}")
    expect(page.get_by_test_id("evaluation-accuracy")).to_have_text("75.0% ± 25.0%")
    expect(page.get_by_test_id("evaluation-summary")).to_contain_text("4 test records recognised")
    expect(page.get_by_test_id("evaluation-left-out")).to_contain_text("Left out: 2 objects with too few records")
    expect(page.get_by_test_id("evaluation-left-out-table").locator("tbody tr")).to_have_count(2)
    _shot(page, "dashboard-evaluation-left-out")
    page.goto(f"{live_server.url}/#/dash/report/{study}")
    expect(page.get_by_test_id("report-accuracy-value")).to_have_text("75.0% ± 25.0%")
    expect(page.get_by_test_id("report-evaluation")).to_contain_text("2 iterations and 4 test records")
    expect(page.get_by_test_id("report-left-out")).to_contain_text("2 objects had too few labelled records")


def _low_scoring_answer() -> dict:
    """The real recogniser's answer for a cloud of an object with no model (models of two others, one view
    each, ids 1 and 2): its first registrations score low, so it retries the nearest model."""
    import numpy as np

    from worker.jobs import jsonable
    from worker.perception.builder import ViewItem, build_models
    from worker.perception.io import read_cloud
    from worker.perception.recognition import build_index, recognize
    from worker.tasks import _answer

    views = [ViewItem(read_cloud((CLOUDS / f"{lab}_00.pcd").read_bytes(), name=f"{lab}.pcd"), lab, (), lab)
             for lab in ("cookie_tin", "white_bowl")]
    report = build_models(views, None)
    for n, model in enumerate(report.models, 1):
        model.model_id = str(n)
    query = read_cloud((CLOUDS / "pringles_can_00.pcd").read_bytes(), name="pringles.pcd")
    r = recognize(query, build_index(report.models), max_distance=None)
    assert 1.0 - r.candidates[0].s_err < 0.25  # the retry path
    doc = jsonable(_answer(r.to_dict(), {1: None, 2: None}))
    assert all(np.isfinite(c["s_err"]) for c in doc["candidates"])
    return {**doc, "ms": 1000 * r.seconds}


def test_the_recognition_page_lists_each_model_once(browser, live_server: LiveServer) -> None:  # noqa: ANN001
    if not CLOUDS.exists():
        pytest.skip("shared/realdata is not available")
    answer = _low_scoring_answer()
    for page in _page(browser, 1360, 900):
        page.goto(f"{live_server.url}/#/login")
        email, password = live_server.researcher_login()
        page.get_by_test_id("email").fill(email)
        page.get_by_test_id("password").fill(password)
        page.get_by_test_id("submit").click()
        expect(page.get_by_test_id("dashboard")).to_be_visible()
        # no worker runs here: the recogniser's own answer stands in for the worker's reply
        page.route("**/api/v1/recognitions", lambda route: route.fulfill(
            status=200, content_type="application/json", body=json.dumps(answer)))
        page.goto(f"{live_server.url}/#/dash/recognize")
        page.get_by_test_id("field-cloud").set_input_files(str(CLOUDS / "pringles_can_00.pcd"))
        page.get_by_test_id("recognize-upload").click()
        rows = page.get_by_test_id("candidates-table").locator("tbody tr")
        expect(rows).to_have_count(len(answer["candidates"]))
        models = [rows.nth(i).locator("td").nth(2).inner_text() for i in range(rows.count())]
        assert len(models) == len(set(models)) == len({c["model_id"] for c in answer["candidates"]}), models
        _shot(page, "dashboard-recognize-candidates")
