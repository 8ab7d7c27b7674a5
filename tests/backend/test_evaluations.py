"""Evaluations that refuse to guess, against the real app and database (SQLite and PostgreSQL).

`POST /evaluations` counts the study's labelled records of successful pickups per object and refuses
(409, nothing queued) when no object has the 2 a training and a test record need, naming each object;
objects with too few are left out and named on the queued job. The worker's task refuses too (its clouds
may be unreadable), failing the job with the reason; the study report shows why instead of an accuracy.
"""

from __future__ import annotations

import csv
import shutil
from datetime import timedelta
from pathlib import Path

import pytest

from backend.core.blobstore import BlobStore
from backend.models import CanonicalObject, Grasp, Job, JobKind, JobStatus
from backend.services import datasets
from backend.services.evaluations import MIN_RECORDS_PER_OBJECT
from tests.backend.conftest import Api, World, now
from tests.backend.test_dashboard_api import fast_world
from tests.backend.test_study_report import record
from tests.conftest import REALDATA

CLOUDS = REALDATA / "mosd_dev" / "clouds"


def _records(api: Api, w: World, labels: list[str | None], success: bool = True) -> None:
    with api.session() as db:
        db.add_all(record(w, None, label, success) for label in labels)
        db.commit()


def _jobs(api: Api) -> int:
    with api.session() as db:
        return db.query(Job).count()


def test_the_backend_needs_what_the_worker_needs() -> None:
    from worker.evaluate import views_needed

    for fraction in (0.05, 0.5, 0.95):
        assert views_needed(fraction) == MIN_RECORDS_PER_OBJECT


def test_a_study_without_records_is_refused_before_anything_is_queued(api: Api) -> None:
    w = fast_world(api)
    _records(api, w, [None, "mug"], success=True)
    _records(api, w, ["mug", "mug"], success=False)  # failed pickups store no view of the object
    refused = api.post("/evaluations", w.researcher, json={"study_id": w.study["id"], "iterations": 2})
    assert refused.status_code == 409, refused.text
    detail = refused.json()["detail"]
    assert detail == (f"study {w.study['id']} has nothing to evaluate: every object needs at least 2 labelled "
                      "records of a successful pickup (one to train on, one to test), and no object has that many: "
                      "mug has 1 record, needs at least 2 (1 successful record of the study has no label yet)")
    assert _jobs(api) == 0


def test_one_record_per_object_is_refused_naming_each_object(api: Api) -> None:
    w = fast_world(api)
    empty = api.post("/evaluations", w.researcher, json={"study_id": w.study["id"]})
    assert empty.status_code == 409 and "and it has none" in empty.json()["detail"]
    _records(api, w, ["mug", " bowl ", "cup"])
    for fraction in (0.1, 0.5, 0.9):  # 2 is enough, and needed, whatever the fraction
        refused = api.post("/evaluations", w.researcher, json={"study_id": w.study["id"], "train_fraction": fraction})
        assert refused.status_code == 409
        detail = refused.json()["detail"]
        for name in ("bowl", "cup", "mug"):
            assert f"{name} has 1 record, needs at least 2" in detail
    assert _jobs(api) == 0


def test_curated_records_count_under_their_object_and_the_rest_are_left_out_by_name(api: Api) -> None:
    w = fast_world(api)
    _records(api, w, ["toffee box", "Toffifee boxes", "mug"])
    with api.session() as db:  # curation put both spellings on one object, as the worker's label
        toffifee = CanonicalObject(study_id=w.study["id"], name="Toffifee")
        db.add(toffifee)
        db.flush()
        for grasp in db.query(Grasp).filter(Grasp.raw_label.in_(["toffee box", "Toffifee boxes"])):
            grasp.object_id = toffifee.id
        db.commit()
    started = api.post("/evaluations", w.researcher, json={"study_id": w.study["id"], "iterations": 1})
    assert started.status_code == 202, started.text
    job = started.json()
    assert job["message"] == ("queued: 1 object to evaluate; left out 1 object with too few records: "
                              "mug has 1 record, needs at least 2")


def test_access_comes_before_the_count(api: Api) -> None:
    from tests.backend.test_dashboard_api import account

    w = fast_world(api)
    stranger = account(api, "researcher")
    assert api.post("/evaluations", stranger, json={"study_id": w.study["id"]}).status_code == 404


# --- the worker's own refusal -------------------------------------------------------------------

def _import(api: Api, w: World, tmp_path: Path, views: dict[str, int]) -> None:
    """``views[label]`` real Kinect views of each object as the study's records."""
    if not CLOUDS.exists():
        pytest.skip("shared/realdata is not available")
    (tmp_path / "clouds").mkdir()
    with (tmp_path / "manifest.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["cloud", "label"])
        for label, n in views.items():
            for i in range(n):
                shutil.copy(CLOUDS / f"{label}_{i:02d}.pcd", tmp_path / "clouds")
                writer.writerow([f"clouds/{label}_{i:02d}.pcd", label])
    with api.session() as db:
        report = datasets.import_folder(db, BlobStore(api.settings.blob_root), tmp_path, api.settings, w.study["id"])
        db.commit()
    assert not report.problems


def _run_task(api: Api, w: World, monkeypatch: pytest.MonkeyPatch) -> dict:
    """The worker's evaluation task run here on a job written as the API would (past its check)."""
    from worker import tasks

    monkeypatch.setattr(tasks, "get_settings", lambda: api.settings)
    with api.session() as db:
        job = Job(kind=JobKind.evaluation, params={"study_id": w.study["id"], "iterations": 1, "train_fraction": 0.5,
                                                  "seed": 0})
        db.add(job)
        db.commit()
        job_id = job.id
    tasks.evaluate(job_id)
    return api.get(f"/evaluations/{job_id}", w.researcher).json()


def test_the_worker_fails_the_job_when_no_record_is_left_to_test(api: Api, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    w = fast_world(api)
    _import(api, w, tmp_path, {"cookie_tin": 2, "white_bowl": 1})
    with api.session() as db:  # one of the tin's clouds is unreadable by the time the worker runs
        tin = db.query(Grasp).filter(Grasp.raw_label == "cookie_tin").order_by(Grasp.id).first()
        assert tin is not None
        BlobStore(api.settings.blob_root).path_for(tin.cloud_sha256).unlink()
    job = _run_task(api, w, monkeypatch)
    assert job["status"] == "failed", job
    assert job["error"] == ("nothing to evaluate: every object needs at least 2 records (one to train on, one to "
                            "test), and none has that many: cookie_tin has 1 record, needs at least 2; "
                            "white_bowl has 1 record, needs at least 2")
    assert job["message"] == f"refused: {job['error']}"
    result = job["result"]
    assert result["refused"] == job["error"] and result["test_views"] == 0
    assert [o["object"] for o in result["left_out"]] == ["cookie_tin", "white_bowl"]
    assert any("cloud unreadable" in s["reason"] for s in result["skipped_views"])
    # the study report shows why, not an accuracy
    e = api.get(f"/studies/{w.study['id']}/report", w.researcher).json()["evaluation"]
    assert e["job_id"] == job["id"] and e["accuracy_mean"] is None and e["accuracy_std"] is None
    assert e["no_accuracy_reason"] == f"evaluation #{job['id']} was refused: {job['error']}"
    assert [o["records"] for o in e["left_out"]] == [1, 1]


def test_the_worker_evaluates_the_objects_that_have_enough_and_names_the_rest(api: Api, tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    w = fast_world(api)
    _import(api, w, tmp_path, {"cookie_tin": 2, "white_bowl": 1})
    job = _run_task(api, w, monkeypatch)
    assert job["status"] == "succeeded", job
    result = job["result"]
    assert result["confusion"]["labels"] == ["cookie_tin"] and result["test_views"] == 1
    assert result["left_out"] == [{"object": "white_bowl", "views": 1, "needed": 2,
                                   "reason": "white_bowl has 1 record, needs at least 2"}]
    assert job["message"].startswith("accuracy ") and job["message"].endswith(
        "over 1 test record of 1 object; left out 1 object with too few records: white_bowl has 1 record, "
        "needs at least 2")
    e = api.get(f"/studies/{w.study['id']}/report", w.researcher).json()["evaluation"]
    assert e["accuracy_mean"] == result["accuracy_mean"] and e["no_accuracy_reason"] is None
    assert e["test_views"] == 1 and e["left_out"][0]["reason"] == "white_bowl has 1 record, needs at least 2"


# --- the report ---------------------------------------------------------------------------------

def test_the_report_shows_no_accuracy_for_an_evaluation_without_test_views(api: Api) -> None:
    """An evaluation stored before they refused: one record per object, '0.0% ± 0.0%'."""
    w = fast_world(api)
    with api.session() as db:
        db.add(Job(kind=JobKind.evaluation, status=JobStatus.succeeded, finished_at=now(),
                   params={"study_id": w.study["id"], "iterations": 2}, result={
                       "accuracy_mean": 0.0, "accuracy_std": 0.0,
                       "iterations": [{"accuracy": 0.0, "test_views": 0}, {"accuracy": 0.0, "test_views": 0}],
                       "confusion": {"labels": ["bowl", "mug"], "predicted": ["bowl", "mug"], "matrix": [[0, 0], [0, 0]]}}))
        db.commit()
    e = api.get(f"/studies/{w.study['id']}/report", w.researcher).json()["evaluation"]
    assert e["accuracy_mean"] is None and e["accuracy_std"] is None and e["test_views"] == 0
    assert "recognised no test view, so it has no accuracy" in e["no_accuracy_reason"]
    assert "at least 2 labelled records" in e["no_accuracy_reason"]


def test_a_succeeded_evaluation_is_reported_over_a_later_refused_one(api: Api) -> None:
    w = fast_world(api)
    t = now()
    with api.session() as db:
        good = Job(kind=JobKind.evaluation, status=JobStatus.succeeded, finished_at=t - timedelta(hours=1),
                   params={"study_id": w.study["id"]}, result={"accuracy_mean": 0.75, "accuracy_std": 0.1,
                                                              "test_views": 8, "iterations": [{}, {}]})
        refused = Job(kind=JobKind.evaluation, status=JobStatus.failed, finished_at=t, error="nothing to evaluate",
                      params={"study_id": w.study["id"]}, result={"refused": "nothing to evaluate", "left_out": []})
        db.add_all([good, refused])
        db.commit()
        good_id = good.id
    e = api.get(f"/studies/{w.study['id']}/report", w.researcher).json()["evaluation"]
    assert e["job_id"] == good_id and e["accuracy_mean"] == 0.75 and e["test_views"] == 8

