"""A Celery worker SIGKILLed in the middle of a model build: the build finishes on the next worker,
each model and merge candidate stored once (checked row by row in ``jobs``, ``object_models`` and
``merge_candidates``). On the embedded default (SQLite, kombu's SQL transport with the platform's
visibility timeout) and on PostgreSQL + Redis, where Redis is also killed and restarted with jobs
queued, and none is lost.

Redis runs privately with an append-only file (fsync on every write); the broker's visibility timeout
is cut to seconds so the dead worker's unacknowledged task comes back without the production wait."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import func, select

from backend.core.blobstore import BlobStore
from backend.models import Job, JobStatus, MergeCandidate, ObjectModelRow
from backend.services import datasets
from tests.backend.conftest import ROOT, Api, World, make_study, make_world
from tests.backend.test_perception_jobs import OBJECTS, _split
from tests.faults.servers import PrivateRedis

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]
VISIBILITY_S = 3


@pytest.fixture
def redis_server(tmp_path: Path) -> Iterator[PrivateRedis]:
    server = PrivateRedis(tmp_path / "redis")
    server.start()
    try:
        yield server
    finally:
        server.kill()


def _start_worker(api: Api, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """A ``crowdgrasp worker`` leading its own process group (so a kill takes its pool process too)."""
    worker = subprocess.Popen([sys.executable, "-m", "crowdgrasp.cli", "worker", "--concurrency", "1", "--loglevel", "INFO"],
                              cwd=ROOT, env=env, stdout=log.open("ab"), stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 60
    while api.get("/health?workers=true").json().get("workers") != "ok":
        assert time.monotonic() < deadline and worker.poll() is None, log.read_text()[-3000:]
    return worker


def _job(api: Api, job_id: int) -> Job:
    with api.session() as db:
        job = db.get(Job, job_id)
        assert job is not None
        db.expunge(job)
        return job


def _until(predicate: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() < deadline, what
        time.sleep(0.1)


def _study_with_views(api: Api, w: World, tmp_path: Path, objects: tuple[str, ...], views: int, name: str) -> int:
    study_id = w.study["id"] if name == "first" else make_study(api, w.researcher, name=f"Grasping {name}")["id"]
    train_dir, _ = _split(tmp_path / name, objects, views)
    with api.session() as db:
        datasets.import_folder(db, BlobStore(api.settings.blob_root), train_dir, api.settings, study_id)
        db.commit()
    return study_id


def _build(api: Api, w: World, study_id: int) -> int:
    response = api.post("/model-builds", w.researcher, json={"study_id": study_id, "mode": "full"})
    assert response.status_code == 202, response.text
    return int(response.json()["id"])


def _kill_mid_registration(api: Api, worker: subprocess.Popen[bytes], job_id: int) -> None:
    """SIGKILL the worker's whole process group once a label task of the build is registering pairs."""
    try:
        _until(lambda: "pairwise registrations tested" in (_job(api, job_id).message or ""), 60,
               "the build never started registering")
    finally:
        os.killpg(worker.pid, signal.SIGKILL)
        worker.wait()
    assert _job(api, job_id).status == JobStatus.running


def _check_builds(api: Api, jobs: dict[str, int], studies: dict[str, int], labels: dict[str, set[str]]) -> None:
    """Every job succeeded once; each study's models are its job's, stored once, with their candidates."""
    blobs = BlobStore(api.settings.blob_root)
    with api.session() as db:
        for name, job_id in jobs.items():
            job = db.get(Job, job_id)
            assert job is not None and job.status == JobStatus.succeeded and job.error is None, (name, job and job.message)
            assert job.progress == 1.0 and job.finished_at is not None and job.result is not None
            rows = list(db.scalars(select(ObjectModelRow).where(ObjectModelRow.study_id == studies[name])))
            # every model of the study is this job's, stored once, active, its cloud whole in the blob store
            assert sorted(r.id for r in rows) == sorted(job.result["model_ids"]), (name, job.result)
            assert all(r.job_id == job_id and r.active for r in rows)
            assert len(rows) == job.result["models"] >= 1, (name, job.result)
            assert {r.label for r in rows} == labels[name]
            for row in rows:
                assert blobs.get(row.blob_sha256)  # verifies the sha256
            candidates = list(db.scalars(select(MergeCandidate).where(MergeCandidate.job_id == job_id)))
            # the pair tests worth a verdict (worker.merge_tasks.review_selection), each stored once
            assert len(candidates) == job.result["merge_candidates"] <= job.result["pairs_tested"], (name, job.result)
            pairs = [(c.label, tuple(c.base_view_ids), tuple(c.target_view_ids)) for c in candidates]
            assert len(set(pairs)) == len(pairs), f"{name}: a pair stored twice"
        assert db.scalar(select(func.count()).select_from(Job)) == len(jobs)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_killed_worker_loses_no_build_on_the_embedded_default(api: Api, database_url: str, tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("CROWDGRASP_BROKER_URL", "CROWDGRASP_RESULT_BACKEND")}
    env |= {"CROWDGRASP_DATA_DIR": str(api.settings.data_dir), "CROWDGRASP_DATABASE_URL": database_url,
            "CROWDGRASP_BROKER_VISIBILITY_TIMEOUT_SECONDS": str(VISIBILITY_S)}
    w = make_world(api)
    studies = {"first": _study_with_views(api, w, tmp_path, OBJECTS[:2], 3, "first")}
    log = tmp_path / "worker.log"
    first = _start_worker(api, env, log)
    jobs = {"first": _build(api, w, studies["first"])}
    _kill_mid_registration(api, first, jobs["first"])
    broker = sqlite3.connect(api.settings.data_dir / "celery-broker.db")
    in_flight = broker.execute("SELECT COUNT(*) FROM crowdgrasp_deliveries").fetchone()[0]
    assert in_flight >= 1, "no task was in flight when the worker died"

    killed_at = time.monotonic()
    time.sleep(max(VISIBILITY_S + 0.5 - (time.monotonic() - killed_at), 0))
    second = _start_worker(api, env, log)
    try:
        _until(lambda: _job(api, jobs["first"]).status in (JobStatus.succeeded, JobStatus.failed), 120,
               f"the build is still {_job(api, jobs['first']).status}: {_job(api, jobs['first']).message}")
        # acknowledged tasks leave the broker; nothing stays delivered-but-unacknowledged
        _until(lambda: broker.execute("SELECT COUNT(*) FROM crowdgrasp_deliveries").fetchone()[0] == 0, 10,
               "deliveries left unacknowledged")
    finally:
        second.send_signal(signal.SIGTERM)
        second.wait(timeout=30)
    assert "re-queued" in log.read_text()
    invisible = broker.execute("SELECT COUNT(*) FROM kombu_message WHERE visible = 0").fetchone()[0]
    assert invisible == 0, f"{invisible} delivered messages left behind"
    broker.close()
    _check_builds(api, jobs, studies, {"first": set(OBJECTS[:2])})


@pytest.mark.redis
@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
def test_a_killed_worker_and_a_restarted_redis_lose_no_job(api: Api, database_url: str, redis_server: PrivateRedis,
                                                           tmp_path: Path) -> None:
    api.settings.broker_url = api.settings.result_backend = redis_server.url
    env = {**os.environ, "CROWDGRASP_DATA_DIR": str(api.settings.data_dir), "CROWDGRASP_DATABASE_URL": database_url,
           "CROWDGRASP_BROKER_URL": redis_server.url, "CROWDGRASP_RESULT_BACKEND": redis_server.url,
           "CROWDGRASP_BROKER_VISIBILITY_TIMEOUT_SECONDS": str(VISIBILITY_S)}
    w = make_world(api)
    studies = {"first": _study_with_views(api, w, tmp_path, OBJECTS[:2], 3, "first"),
               "second": _study_with_views(api, w, tmp_path, OBJECTS[2:3], 2, "second"),
               "third": _study_with_views(api, w, tmp_path, ("juice_carton",), 2, "third")}
    broker = redis_server.client()
    log = tmp_path / "worker.log"

    # 1. a worker dies (SIGKILL, its whole process group) while a label of the first build is registering
    first = _start_worker(api, env, log)
    jobs = {"first": _build(api, w, studies["first"])}
    _kill_mid_registration(api, first, jobs["first"])
    killed_at = time.monotonic()
    assert broker.hlen("unacked") >= 1, "no task was in flight when the worker died"

    # 2. with no worker, two more builds queue up; then Redis dies and restarts from its append-only file
    jobs["second"], jobs["third"] = _build(api, w, studies["second"]), _build(api, w, studies["third"])
    assert broker.llen("builds") == 2
    redis_server.restart()
    broker = redis_server.client()
    assert broker.llen("builds") == 2 and broker.hlen("unacked") >= 1, "Redis lost queued or in-flight tasks"

    # 3. a new worker, once the dead one's task is past the visibility timeout, finishes everything
    time.sleep(max(VISIBILITY_S + 0.5 - (time.monotonic() - killed_at), 0))
    second = _start_worker(api, env, log)
    try:
        _until(lambda: all(_job(api, j).status in (JobStatus.succeeded, JobStatus.failed) for j in jobs.values()), 120,
               f"jobs still unfinished: {[(n, _job(api, j).status, _job(api, j).message) for n, j in jobs.items()]}")
        _until(lambda: broker.hlen("unacked") == 0 and broker.llen("builds") == 0, 10, "tasks left in the broker")
    finally:
        second.send_signal(signal.SIGTERM)
        second.wait(timeout=30)

    _check_builds(api, jobs, studies, {"first": set(OBJECTS[:2]), "second": set(OBJECTS[2:3]), "third": {"juice_carton"}})
