"""Celery tasks: model builds, recognition and evaluation over the platform's grasp records.

The backend enqueues them by name (``worker.tasks.<name>``) and never imports this module, so Open3D
stays out of the web process. Each task takes ids, opens its own database session, reports progress
through its job row and task state, and writes its results in one transaction: a build that crashes
leaves the previous models active.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from dataclasses import dataclass
from collections.abc import Callable
from typing import Any

import numpy as np
from celery import Task
from sqlalchemy import select
from sqlalchemy.exc import OperationalError

from backend.core.blobstore import BlobStore
from backend.core.celery_app import get_celery
from backend.core.config import Settings, get_settings
from backend.core.db import session_scope, utcnow
from backend.models import CanonicalObject, Grasp, Job, JobStatus, ObjectModelRow

log = logging.getLogger(__name__)
app = get_celery()

# Transient faults worth a retry: the database or the blob volume briefly unavailable.
TRANSIENT = (OperationalError, ConnectionError, TimeoutError)
PROGRESS_EVERY_S = 0.5


@app.task(name="worker.tasks.ping")
def ping() -> dict[str, object]:
    """A health check: which worker answered (used by ``GET /api/v1/health?workers=true``)."""
    return {"worker": socket.gethostname(), "pid": os.getpid()}


# --- shared glue ----------------------------------------------------------------------------------

def jsonable(value: Any) -> Any:
    """Results travel as JSON (Celery, the job row): NumPy scalars and arrays become plain values."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def grasp_label(grasp: Grasp, objects: dict[int, str]) -> str | None:
    """Models are built per canonical object when the crowd label is mapped, else per label."""
    if grasp.object_id is not None and grasp.object_id in objects:
        return objects[grasp.object_id]
    label = (grasp.raw_label or "").strip()
    return label or None


def pose_of(grasp: Grasp) -> np.ndarray | None:
    from worker.perception.grasps import pose_matrix

    pose = grasp.gripper_pose or {}
    if "position" not in pose or "orientation" not in pose:
        return None
    return pose_matrix(pose["position"], pose["orientation"])


class JobProgress:
    """Writes a job's progress at most every PROGRESS_EVERY_S, in its own short transaction, and
    mirrors it into the Celery task state (from a task) or a callback (the CLI's progress bar)."""

    def __init__(self, task: Task | None, job_id: int, url: str,
                 echo: Callable[[float, str], None] | None = None) -> None:
        self.task, self.job_id, self.url, self.echo = task, job_id, url, echo
        self._last = 0.0

    def __call__(self, fraction: float, message: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < PROGRESS_EVERY_S:
            return
        self._last = now
        fraction = float(min(max(fraction, 0.0), 1.0))
        with session_scope(self.url) as db:
            job = db.get(Job, self.job_id)
            if job is not None:
                job.progress, job.message = fraction, message
        if self.echo is not None:
            self.echo(fraction, message)
        if self.task is not None and self.task.request.id:
            self.task.update_state(state="PROGRESS", meta={"job_id": self.job_id, "progress": fraction,
                                                           "message": message})


def _start(job_id: int, url: str) -> dict[str, Any]:
    with session_scope(url) as db:
        job = db.get(Job, job_id)
        if job is None:
            raise LookupError(f"job {job_id} does not exist")
        job.status, job.started_at, job.progress, job.error = JobStatus.running, utcnow(), 0.0, None
        return dict(job.params or {})


def _fail(job_id: int, url: str, error: str) -> None:
    with session_scope(url) as db:
        job = db.get(Job, job_id)
        if job is not None:
            job.status, job.error, job.finished_at = JobStatus.failed, error, utcnow()


@dataclass
class CollectedViews:
    items: list[Any]  # worker.perception.builder.ViewItem
    skipped: list[tuple[str, str]]
    labels: set[str]


def collect_views(db, blobs: BlobStore, params: dict[str, Any], exclude_view_ids: set[str] = frozenset()) -> CollectedViews:  # noqa: ANN001
    """Every successful, labelled grasp in scope as a view (cloud + its grasp, in the robot base frame)."""
    from worker.perception.builder import ViewItem
    from worker.perception.errors import CloudError
    from worker.perception.grasps import Grasp as ModelGrasp
    from worker.perception.io import read_cloud

    objects = dict(db.execute(select(CanonicalObject.id, CanonicalObject.name)).all())
    query = select(Grasp).where(Grasp.success.is_(True)).order_by(Grasp.id)
    if params.get("study_id") is not None:
        query = query.where(Grasp.study_id == params["study_id"])
    if params.get("object_ids"):
        query = query.where(Grasp.object_id.in_(params["object_ids"]))
    items, skipped, labels = [], [], set()
    for row in db.scalars(query):
        view_id = str(row.id)
        label = grasp_label(row, objects)
        if label is None:
            skipped.append((view_id, "no label yet"))
            continue
        labels.add(label)
        if view_id in exclude_view_ids:
            continue
        try:
            cloud = read_cloud(blobs.get(row.cloud_sha256), name=f"grasp-{row.id}.{row.cloud_format}")
        except (FileNotFoundError, CloudError, ValueError) as exc:
            skipped.append((view_id, f"cloud unreadable: {exc}"))
            continue
        pose = pose_of(row)
        grasps = (ModelGrasp(pose, 1, 1, grasp_id=view_id, source_view=view_id),) if pose is not None else ()
        items.append(ViewItem(cloud, label, grasps, view_id))
    return CollectedViews(items, skipped, labels)


# --- model builds ---------------------------------------------------------------------------------

@app.task(bind=True, name="worker.tasks.build_models", acks_late=True, autoretry_for=TRANSIENT,
          retry_backoff=True, retry_backoff_max=60, max_retries=3)
def build_models(self: Task, job_id: int) -> dict[str, Any]:
    """Build object models from the grasp records in the job's scope (Algorithm 1).

    ``params``: ``study_id`` (None: every grasp), ``object_ids``, ``mode`` ``incremental`` (new views
    merge into the active models, the paper's way) or ``full`` (rebuild from all views).
    """
    settings = get_settings()
    return _run_job(job_id, settings, lambda params: run_build(
        job_id, params, settings, JobProgress(self, job_id, settings.sqlalchemy_url)))


def _run_job(job_id: int, settings: Settings, work: Callable[[dict[str, Any]], dict[str, Any]]) -> dict[str, Any]:
    """Mark the job running and do its work; a transient fault propagates (Celery retries the task),
    any other failure is recorded on the job, which is what the user sees."""
    url = settings.sqlalchemy_url
    try:
        return work(_start(job_id, url))
    except TRANSIENT:
        raise
    except Exception as exc:
        log.exception("job %d failed", job_id)
        _fail(job_id, url, f"{type(exc).__name__}: {exc}")
        return {"job_id": job_id, "status": "failed", "error": str(exc)}


def _active_models(db, study_id: int | None):  # noqa: ANN001, ANN202
    query = select(ObjectModelRow).where(ObjectModelRow.active.is_(True))
    query = query.where(ObjectModelRow.study_id.is_(None) if study_id is None else ObjectModelRow.study_id == study_id)
    return list(db.scalars(query))


def run_build(job_id: int, params: dict[str, Any], settings: Settings, progress: JobProgress,
              dataset_views: CollectedViews | None = None) -> dict[str, Any]:
    """Build models for a running job and store them (the task and ``crowdgrasp models build``).

    The views come from the grasp records in scope, or, for a dataset folder, from ``dataset_views``
    (which then replace the global models).
    """
    from worker.perception.builder import build_models as build
    from worker.perception.store import model_from_bytes, model_to_bytes, model_to_dict

    url = settings.sqlalchemy_url
    blobs = BlobStore(settings.blob_root)
    study_id = params.get("study_id")
    incremental = params.get("mode", "incremental") == "incremental" and dataset_views is None
    with session_scope(url) as db:
        old_rows = _active_models(db, study_id) if incremental else []
        existing = [model_from_bytes(blobs.get(r.blob_sha256)) for r in old_rows]
        already = {v["view_id"] for r in old_rows for v in r.views}
        views = dataset_views or collect_views(db, blobs, params, exclude_view_ids=already)
    if params.get("object_ids"):
        existing = [m for m in existing if m.label in views.labels]
    by_label: dict[str, int] = {}
    for item in views.items:
        by_label[item.label] = by_label.get(item.label, 0) + 1
    for m in existing:
        by_label[m.label] = by_label.get(m.label, 0) + 1
    pair_budget = max(1, sum(n * (n - 1) // 2 for n in by_label.values()))
    progress(0.02, f"building models from {len(views.items)} new views of {len(views.labels)} objects", force=True)
    report = build(views.items, existing=existing,
                   progress=lambda done: progress(0.05 + 0.9 * min(done / pair_budget, 1.0),
                                                  f"{done} pairwise registrations tested"))
    skipped = views.skipped + list(report.skipped)
    progress(0.97, "storing the models", force=True)
    with session_scope(url) as db:
        objects_by_name = {o.name: o.id for o in db.scalars(select(CanonicalObject))}
        built_labels = {m.label for m in report.models}
        # One transaction: the new models appear and the ones they replace retire together.
        for row in _active_models(db, study_id):
            if not incremental or row.label in built_labels:
                row.active = False
        ids = []
        for model in report.models:
            meta = model_to_dict(model)
            row = ObjectModelRow(job_id=job_id, study_id=study_id, label=model.label,
                                 object_id=objects_by_name.get(model.label), blob_sha256=blobs.put(model_to_bytes(model)),
                                 points=len(model.cloud), views=jsonable(meta["views"]), grasps=jsonable(meta["grasps"]),
                                 active=True)
            db.add(row)
            db.flush()
            ids.append(row.id)
        result = jsonable({"models": len(report.models), "model_ids": ids, "objects": len(built_labels),
                  "new_views": len(views.items), "pairs_tested": report.pairs_tested, "merges": report.merges,
                  "seconds": report.seconds, "skipped": [{"view": v, "reason": r} for v, r in skipped]})
        job = db.get(Job, job_id)
        job.status, job.progress, job.finished_at, job.result = JobStatus.succeeded, 1.0, utcnow(), result
        job.message = (f"built {len(report.models)} models of {len(built_labels)} objects"
                       + (f"; skipped {len(skipped)} views" if skipped else ""))
    progress(1.0, job.message, force=True)
    log.info("model build job %d: %s", job_id, result)
    return {"job_id": job_id, "status": "succeeded", **result}


# --- recognition ----------------------------------------------------------------------------------

_index_cache: dict[tuple, Any] = {}


def _index_for(rows: list[ObjectModelRow], blobs: BlobStore):  # noqa: ANN202
    """The recognition index of these model rows, built once per set of models in this worker."""
    from worker.perception.recognition import build_index
    from worker.perception.store import model_from_bytes

    key = tuple(sorted((r.id, r.blob_sha256) for r in rows))
    if key not in _index_cache:
        _index_cache.clear()
        models = []
        for r in rows:
            model = model_from_bytes(blobs.get(r.blob_sha256))
            model.model_id = str(r.id)
            models.append(model)
        _index_cache[key] = build_index(models)
    return _index_cache[key]


@app.task(bind=True, name="worker.tasks.recognize", acks_late=True, autoretry_for=TRANSIENT, max_retries=2)
def recognize(self: Task, cloud_sha256: str, filename: str, params: dict[str, Any]) -> dict[str, Any]:
    """Recognise an uploaded cloud (already in the blob store) against the active models.

    ``params``: ``study_id`` (None: the global models), ``segment`` (a whole tabletop scene: answer per
    object), ``alpha``. Answers ``{"error": ...}`` for a cloud the library refuses (the API makes it a 422).
    """
    from worker.perception.errors import PerceptionError
    from worker.perception.io import read_cloud
    from worker.perception.recognition import recognize as recognize_cloud
    from worker.perception.recognition import recognize_scene

    settings = get_settings()
    blobs = BlobStore(settings.blob_root)
    t0 = time.perf_counter()
    with session_scope(settings.sqlalchemy_url) as db:
        rows = _active_models(db, params.get("study_id"))
        labels_to_objects = {r.id: r.object_id for r in rows}
    if not rows:
        return {"error": "no models have been built yet: run a model build first", "status_code": 409}
    try:
        index = _index_for(rows, blobs)
        cloud = read_cloud(blobs.get(cloud_sha256), name=filename)
        alpha = float(params.get("alpha", 0.5))
        if params.get("segment"):
            objects = [_answer(found, labels_to_objects) for found in recognize_scene(cloud, index, alpha=alpha)]
            return jsonable({"objects": objects, "ms": 1000 * (time.perf_counter() - t0)})
        answer = _answer(recognize_cloud(cloud, index, alpha=alpha).to_dict(), labels_to_objects)
        return jsonable({**answer, "ms": 1000 * (time.perf_counter() - t0)})
    except PerceptionError as exc:
        return {"error": str(exc), "status_code": 422}


def _answer(doc: dict[str, Any], labels_to_objects: dict[int, int | None]) -> dict[str, Any]:
    """A recognition document with the model id as the database's id and its canonical object."""
    model_id = int(doc["model_id"]) if doc.get("model_id") not in (None, "") else None
    kept = {k: doc[k] for k in ("label", "score", "candidates", "grasps", "model_to_query", "centroid",
                                "bbox_min", "bbox_max", "points") if k in doc}
    return {**kept, "model_id": model_id,
            "object_id": labels_to_objects.get(model_id) if model_id is not None else None}


# --- evaluation -----------------------------------------------------------------------------------

@app.task(bind=True, name="worker.tasks.evaluate", acks_late=True, autoretry_for=TRANSIENT, max_retries=2)
def evaluate(self: Task, job_id: int) -> dict[str, Any]:
    """The paper's protocol on a study's labelled grasps: ``params`` = ``study_id``, ``iterations``,
    ``train_fraction``, ``seed``."""
    from worker.evaluate import EvalConfig
    from worker.evaluate import evaluate as run_protocol

    settings = get_settings()
    url = settings.sqlalchemy_url

    def work(params: dict[str, Any]) -> dict[str, Any]:
        progress = JobProgress(self, job_id, url)
        with session_scope(url) as db:
            views = collect_views(db, BlobStore(settings.blob_root), params)
        progress(0.05, f"evaluating on {len(views.items)} views of {len(views.labels)} objects", force=True)
        config = EvalConfig(iterations=int(params.get("iterations", 5)),
                            train_fraction=float(params.get("train_fraction", 0.5)), seed=int(params.get("seed", 0)))
        result = jsonable(run_protocol([(i.view_id, i.label, i.cloud) for i in views.items], config, progress=False))
        result["skipped_views"] = [{"view": v, "reason": r} for v, r in views.skipped]
        with session_scope(url) as db:
            job = db.get(Job, job_id)
            job.status, job.progress, job.finished_at, job.result = JobStatus.succeeded, 1.0, utcnow(), result
            job.message = f"accuracy {result['accuracy_mean']:.3f} ± {result['accuracy_std']:.3f}"
        return {"job_id": job_id, "status": "succeeded"}

    return _run_job(job_id, settings, work)
