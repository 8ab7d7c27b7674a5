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
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from celery import Task
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.core.blobstore import BlobStore, UploadStore
from backend.core.celery_app import QUEUE_BUILDS, QUEUE_REGISTRATION, get_celery
from backend.core.config import Settings, get_settings
from backend.core.db import session_scope, utcnow
from backend.core.replies import send_reply
from backend.models import CanonicalObject, Grasp, Job, JobStatus, MergeCandidate, ObjectModelRow
from backend.services.datasets import grasp_up
from backend.services.merges import record_candidates
from worker.jobs import PROGRESS_EVERY_S, TRANSIENT, JobProgress, fail_job, job_row, jsonable, run_job
from worker.merge_tasks import prune_candidates, review_selection

if TYPE_CHECKING:  # Open3D loads only where a task needs it
    from worker.perception.recognition import ModelIndex

log = logging.getLogger(__name__)
app = get_celery()


@app.task(name="worker.tasks.ping")
def ping() -> dict[str, object]:
    """A health check: which worker answered (used by ``GET /api/v1/health?workers=true``)."""
    return {"worker": socket.gethostname(), "pid": os.getpid()}


# --- shared glue ----------------------------------------------------------------------------------

def grasp_label(object_id: int | None, raw_label: str | None, objects: dict[int, str]) -> str | None:
    """Models are built per canonical object when the crowd label is mapped, else per label."""
    if object_id is not None and object_id in objects:
        return objects[object_id]
    label = (raw_label or "").strip()
    return label or None


def pose_of(grasp: Grasp) -> np.ndarray | None:
    from worker.perception.grasps import pose_matrix

    pose = grasp.gripper_pose or {}
    if "position" not in pose or "orientation" not in pose:
        return None
    return pose_matrix(pose["position"], pose["orientation"])


@dataclass
class CollectedViews:
    items: list[Any]  # worker.perception.builder.ViewItem
    skipped: list[tuple[str, str]]
    labels: set[str]


def collect_views(db: Session, blobs: BlobStore, params: dict[str, Any],
                  exclude_view_ids: frozenset[str] | set[str] = frozenset()) -> CollectedViews:
    """Every successful, labelled grasp in scope as a view (cloud + its grasp, in the robot base frame)."""
    objects = dict(db.execute(select(CanonicalObject.id, CanonicalObject.name)).all())
    query = select(Grasp).where(Grasp.success.is_(True)).order_by(Grasp.id)
    if params.get("study_id") is not None:
        query = query.where(Grasp.study_id == params["study_id"])
    if params.get("object_ids"):
        query = query.where(Grasp.object_id.in_(params["object_ids"]))
    items, skipped, labels = [], [], set()
    for row in db.scalars(query):
        view_id = str(row.id)
        label = grasp_label(row.object_id, row.raw_label, objects)
        if label is None:
            skipped.append((view_id, "no label yet"))
            continue
        labels.add(label)
        if view_id in exclude_view_ids:
            continue
        item, problem = view_item(row, label, blobs)
        if item is None:
            skipped.append((view_id, problem))
            continue
        items.append(item)
    return CollectedViews(items, skipped, labels)


def view_item(row: Grasp, label: str, blobs: BlobStore) -> tuple[Any | None, str]:
    """A grasp record as a view for the builder (cloud + its grasp, robot base frame), or why it can't be."""
    from worker.perception.builder import ViewItem
    from worker.perception.errors import CloudError
    from worker.perception.grasps import Grasp as ModelGrasp
    from worker.perception.io import read_cloud

    view_id = str(row.id)
    try:
        cloud = read_cloud(blobs.get(row.cloud_sha256), name=f"grasp-{row.id}.{row.cloud_format}")
    except (FileNotFoundError, CloudError, ValueError) as exc:
        return None, f"cloud unreadable: {exc}"
    pose = pose_of(row)
    grasps = (ModelGrasp(pose, 1, 1, grasp_id=view_id, source_view=view_id),) if pose is not None else ()
    camera = (row.camera_pose or {}).get("position")
    viewpoint = np.asarray(camera, dtype=np.float64) if camera is not None and len(camera) == 3 else None
    # a robot's clouds are in its base frame (+z up), so the builder registers them upright
    return ViewItem(cloud, label, grasps, view_id, viewpoint=viewpoint, up=grasp_up(row)), ""


# --- model builds ---------------------------------------------------------------------------------
#
# A build runs in three stages: ``build_models`` plans it (which views and existing models each
# object label gets), one ``build_label`` task per label runs Algorithm 1 for that label, spread over
# every worker as a chord, and ``finish_build`` stores all the labels' models in one transaction.
# Labels are independent graphs, so this is where the pairwise registrations parallelise; a label's
# own pair tests stay in one task because each merge decides which pairs are tested next.

def _active_models(db: Session, study_id: int | None) -> list[ObjectModelRow]:
    query = select(ObjectModelRow).where(ObjectModelRow.active.is_(True))
    query = query.where(ObjectModelRow.study_id.is_(None) if study_id is None else ObjectModelRow.study_id == study_id)
    return list(db.scalars(query))


def pair_count(views: int) -> int:
    """Algorithm 1's first pass over ``views`` nodes: every pair (at least one, for progress shares)."""
    return max(1, views * (views - 1) // 2)


@dataclass
class LabelWork:
    """One label's share of a build: the grasp views to add and the active models they may merge into."""

    label: str
    view_ids: list[int]
    existing_model_ids: list[int]

    @property
    def pairs(self) -> int:
        return pair_count(len(self.view_ids) + len(self.existing_model_ids))

    def to_json(self) -> dict[str, Any]:
        return {"label": self.label, "view_ids": self.view_ids, "existing_model_ids": self.existing_model_ids}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> LabelWork:
        return cls(str(doc["label"]), [int(v) for v in doc["view_ids"]], [int(m) for m in doc["existing_model_ids"]])


@dataclass
class BuildPlan:
    labels: list[LabelWork]
    skipped: list[tuple[str, str]]

    @property
    def pairs(self) -> int:
        return sum(w.pairs for w in self.labels)


def plan_build(params: dict[str, Any], settings: Settings) -> BuildPlan:
    """Which grasp views and active models each label's Algorithm 1 run takes (no clouds are read here)."""
    study_id = params.get("study_id")
    incremental = params.get("mode", "incremental") == "incremental"
    with session_scope(settings.sqlalchemy_url) as db:
        objects = dict(db.execute(select(CanonicalObject.id, CanonicalObject.name)).all())
        old_rows = _active_models(db, study_id) if incremental else []
        already = {str(v["view_id"]) for r in old_rows for v in r.views}
        query = select(Grasp.id, Grasp.object_id, Grasp.raw_label).where(Grasp.success.is_(True)).order_by(Grasp.id)
        if study_id is not None:
            query = query.where(Grasp.study_id == study_id)
        if params.get("object_ids"):
            query = query.where(Grasp.object_id.in_(params["object_ids"]))
        views: dict[str, list[int]] = {}
        skipped: list[tuple[str, str]] = []
        for grasp_id, object_id, raw_label in db.execute(query):
            label = grasp_label(object_id, raw_label, objects)
            if label is None:
                skipped.append((str(grasp_id), "no label yet"))
                continue
            views.setdefault(label, [])
            if str(grasp_id) not in already:
                views[label].append(int(grasp_id))
        existing: dict[str, list[int]] = {}
        for row in old_rows:
            if row.label in views:
                existing.setdefault(row.label, []).append(row.id)
    # a label with nothing new keeps its models as they are
    labels = [LabelWork(label, ids, existing.get(label, [])) for label, ids in sorted(views.items()) if ids]
    return BuildPlan(labels, skipped)


def _view_items(db: Session, blobs: BlobStore, grasp_ids: list[int], label: str) -> tuple[list[Any], list[tuple[str, str]]]:
    items, skipped = [], []
    for row in db.scalars(select(Grasp).where(Grasp.id.in_(grasp_ids)).order_by(Grasp.id)):
        item, problem = view_item(row, label, blobs)
        if item is None:
            skipped.append((str(row.id), problem))
        else:
            items.append(item)
    return items, skipped


def build_label_models(work: LabelWork, settings: Settings, progress: Callable[[int], None] | None = None,
                       items: list[Any] | None = None) -> dict[str, Any]:
    """Algorithm 1 for one label; the models go to the blob store, their rows are written by ``finish_build``.

    ``items`` (a dataset folder's views) replace the grasp views of ``work``. ``progress`` is called with
    the running count of pair tests.
    """
    from worker.merge_tasks import load_active_classifier
    from worker.perception.builder import build_models as build
    from worker.perception.classifier import load_free_default
    from worker.perception.grasps import with_statistics
    from worker.perception.store import model_from_bytes, model_to_bytes, model_to_dict

    blobs = BlobStore(settings.blob_root)
    skipped: list[tuple[str, str]] = []
    with session_scope(settings.sqlalchemy_url) as db:
        if items is None:
            items, skipped = _view_items(db, blobs, work.view_ids, work.label)
        rows = [db.get(ObjectModelRow, model_id) for model_id in work.existing_model_ids]
        existing = []
        for row in rows:
            if row is None:
                continue
            model = model_from_bytes(blobs.get(row.blob_sha256))
            model.model_id = str(row.id)
            # executed grasps' outcomes (on the row, not in the blob) carry over into the rebuilt models
            model.grasps = with_statistics(model.grasps, row.grasps or [])
            existing.append(model)
        classifier, classifier_id = load_active_classifier(db, blobs)
    # the active (or shipped) classifier decides upright pairs, which every grasp record's are;
    # views without an up direction (some dataset folders) are decided by the shipped free tree
    report = build(items, classifier, existing=existing, progress=progress, keep_decisions=True,
                   free_classifier=load_free_default())
    models = []
    for model in report.models:
        meta = model_to_dict(model)
        models.append({"blob_sha256": blobs.put(model_to_bytes(model)), "points": len(model.cloud),
                       "views": meta["views"], "grasps": meta["grasps"]})
    return jsonable({"label": work.label, "models": models, "new_views": len(items), "pairs_tested": report.pairs_tested,
                     "merges": report.merges, "seconds": report.seconds, "replaces": work.existing_model_ids,
                     "skipped": [{"view": v, "reason": r} for v, r in skipped + list(report.skipped)],
                     "decisions": report.decisions, "classifier_id": classifier_id})


def finish_build(job_id: int, params: dict[str, Any], settings: Settings, results: list[dict[str, Any]],
                 skipped: list[dict[str, str]], progress: JobProgress | None = None) -> dict[str, Any]:
    """Store every label's models and retire the ones they replace, in one transaction.

    A label whose build failed keeps its old models; its views are reported as skipped, with why.
    """
    url = settings.sqlalchemy_url
    study_id = params.get("study_id")
    # a full build of the whole scope retires every model in it; otherwise only the rebuilt labels'
    whole_scope = params.get("mode", "incremental") == "full" and not params.get("object_ids")
    skipped = list(skipped)
    built = [r for r in results if "error" not in r]
    failed_labels = {r["label"] for r in results if "error" in r}
    for failed in (r for r in results if "error" in r):
        skipped.append({"view": f"label {failed['label']}", "reason": f"model build failed: {failed['error']}"})
    for r in built:
        skipped.extend(r["skipped"])
    built_labels = {r["label"] for r in built}
    if results and not built:  # nothing could be built: the job failed, and every old model stays
        error = "; ".join(f"{r['label']}: {r['error']}" for r in results)
        fail_job(job_id, url, f"every label failed: {error}")
        return {"job_id": job_id, "status": "failed", "error": error}
    with session_scope(url) as db:
        # the row lock serialises two deliveries of this finish (a worker lost mid-task, its task
        # re-queued while the first still runs): the second waits, then sees the job succeeded
        job = db.get(Job, job_id, with_for_update=True)
        if job is None:
            raise LookupError(f"job {job_id} does not exist")
        if job.status == JobStatus.succeeded:  # a redelivered finish: already stored
            return {"job_id": job_id, "status": "succeeded", **(job.result or {})}
        objects_by_name = {o.name: o.id for o in db.scalars(select(CanonicalObject))}
        # The new models appear and the ones they replace retire together.
        for row in _active_models(db, study_id):
            if row.label in built_labels or (whole_scope and row.label not in failed_labels):
                row.active = False
        ids = []
        for r in built:
            for model in r["models"]:
                row = ObjectModelRow(job_id=job_id, study_id=study_id, label=r["label"],
                                     object_id=objects_by_name.get(r["label"]), blob_sha256=model["blob_sha256"],
                                     points=model["points"], views=model["views"], grasps=model["grasps"], active=True)
                db.add(row)
                db.flush()
                ids.append(row.id)
        # the pair tests worth a verdict (merges made, uncertain ones, a sample) become candidate merges
        # researchers can judge, stored with the models; each label's unjudged backlog stays bounded
        recorded = sum(record_candidates(db, job_id, study_id, review_selection(r.get("decisions", [])),
                                         r.get("classifier_id"))
                       for r in built)
        db.flush()
        pruned = prune_candidates(db, {r["label"] for r in built})
        candidates = recorded if not pruned else int(db.scalar(
            select(func.count()).select_from(MergeCandidate).where(MergeCandidate.job_id == job_id)) or 0)
        result = jsonable({"models": len(ids), "model_ids": ids, "objects": len(built_labels),
                           "merge_candidates": candidates, "merge_candidates_pruned": pruned,
                           "new_views": sum(r["new_views"] for r in built),
                           "pairs_tested": sum(r["pairs_tested"] for r in built),
                           "merges": sum(r["merges"] for r in built),
                           "seconds": sum(r["seconds"] for r in built), "skipped": skipped})
        job.status, job.progress, job.finished_at, job.result = JobStatus.succeeded, 1.0, utcnow(), result
        failures = len(failed_labels)
        job.message = (f"built {len(ids)} models of {len(built_labels)} objects"
                       + (f"; {failures} of {len(results)} objects failed and keep their models" if failures else "")
                       + (f"; skipped {len(skipped) - failures} views" if len(skipped) > failures else ""))
        message = job.message
    if progress is not None:
        progress(1.0, message, force=True)
    log.info("model build job %d: %s", job_id, {k: v for k, v in result.items() if k != "skipped"})
    return {"job_id": job_id, "status": "succeeded", **result}


def run_build(job_id: int, params: dict[str, Any], settings: Settings, progress: JobProgress,
              dataset_views: CollectedViews | None = None) -> dict[str, Any]:
    """A whole build in this process, label after label (``crowdgrasp models build``).

    The views come from the grasp records in scope, or, for a dataset folder, from ``dataset_views``
    (which then replace the global models).
    """
    if dataset_views is not None:
        by_label: dict[str, list[Any]] = {}
        for item in dataset_views.items:
            by_label.setdefault(item.label, []).append(item)
        work: list[tuple[LabelWork, list[Any] | None]] = [(LabelWork(label, [], []), items) for label, items in sorted(by_label.items())]
        skipped = [{"view": v, "reason": r} for v, r in dataset_views.skipped]
        params = {**params, "mode": "full"}
    else:
        plan = plan_build(params, settings)
        work = [(w, None) for w in plan.labels]
        skipped = [{"view": v, "reason": r} for v, r in plan.skipped]
    pairs = [pair_count(len(items)) if items else w.pairs for w, items in work]
    budget = sum(pairs) or 1
    views = sum(len(items) if items else len(w.view_ids) for w, items in work)
    progress(0.02, f"building models from {views} new views of {len(work)} objects", force=True)
    results, done_before = [], 0
    for (w, items), label_pairs in zip(work, pairs):
        def tick(done: int, base: int = done_before, label: str = w.label) -> None:
            progress(0.05 + 0.9 * min((base + done) / budget, 1.0), f"{label}: {base + done} pairwise registrations tested")
        try:
            results.append(build_label_models(w, settings, tick, items))
        except TRANSIENT:
            raise
        except Exception as exc:  # noqa: BLE001 - one label failing must not lose the others
            log.exception("model build job %d: label %s failed", job_id, w.label)
            results.append({"label": w.label, "error": f"{type(exc).__name__}: {exc}"})
        done_before += label_pairs
    progress(0.97, "storing the models", force=True)
    return finish_build(job_id, params, settings, results, skipped, progress)


class SharedProgress:
    """Progress of one label task, added to the job's shared progress (many tasks write it at once)."""

    def __init__(self, task: Task, job_id: int, url: str, share: float, label: str, pairs: int) -> None:
        self.task, self.job_id, self.url, self.share, self.label, self.pairs = task, job_id, url, share, label, pairs
        self._reported = 0.0
        self._last = 0.0

    def __call__(self, done: int, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now - self._last < PROGRESS_EVERY_S:
            return
        self._last = now
        fraction = 1.0 if final else min(done / self.pairs, 1.0)
        delta = self.share * fraction - self._reported
        if delta > 0:
            self._reported += delta
            add_progress(self.url, self.job_id, delta, f"{self.label}: {done} pairwise registrations tested")
        if self.task.request.id:
            self.task.update_state(state="PROGRESS", meta={"job_id": self.job_id, "label": self.label,
                                                           "progress": fraction})


def add_progress(url: str, job_id: int, delta: float, message: str) -> None:
    """Add to a job's progress atomically (label tasks of one build run on several workers at once)."""
    from sqlalchemy import case, update

    raised = Job.progress + delta
    with session_scope(url) as db:
        db.execute(update(Job).where(Job.id == job_id, Job.status == JobStatus.running)
                   .values(progress=case((raised > 0.95, 0.95), else_=raised), message=message))


@app.task(bind=True, name="worker.tasks.build_models", acks_late=True, autoretry_for=TRANSIENT,
          retry_backoff=True, retry_backoff_max=60, max_retries=3)
def build_models(self: Task, job_id: int) -> dict[str, Any]:
    """Build object models from the grasp records in the job's scope (Algorithm 1), one task per label.

    ``params``: ``study_id`` (None: every grasp), ``object_ids``, ``mode`` ``incremental`` (new views
    merge into the active models, the paper's way) or ``full`` (rebuild from all views).
    """
    from celery import chord

    settings = get_settings()
    url = settings.sqlalchemy_url

    def work(params: dict[str, Any]) -> dict[str, Any]:
        with session_scope(url) as db:
            launched = (job_row(db, job_id).result or {}).get("finish_task")
        if launched:  # a redelivered plan task: the label tasks are already on their way
            return {"job_id": job_id, "status": "running", "finish_task": launched}
        plan = plan_build(params, settings)
        skipped = [{"view": v, "reason": r} for v, r in plan.skipped]
        progress = JobProgress(self, job_id, url)
        if not plan.labels:
            return finish_build(job_id, params, settings, [], skipped, progress)
        views = sum(len(w.view_ids) for w in plan.labels)
        progress(0.02, f"building models from {views} new views of {len(plan.labels)} objects "
                       f"in {len(plan.labels)} parallel tasks", force=True)
        header = [build_label.s(job_id, w.to_json(), 0.93 * w.pairs / plan.pairs).set(queue=QUEUE_REGISTRATION)
                  for w in plan.labels]
        finish = chord(header)(finish_build_task.s(job_id, params, skipped).set(queue=QUEUE_BUILDS))
        with session_scope(url) as db:
            job_row(db, job_id).result = {"finish_task": finish.id, "labels": len(plan.labels)}
        return {"job_id": job_id, "status": "running", "finish_task": finish.id}

    return run_job(job_id, settings, work)


@app.task(bind=True, name="worker.tasks.build_label", acks_late=True, autoretry_for=TRANSIENT,
          retry_backoff=True, retry_backoff_max=60, max_retries=3)
def build_label(self: Task, job_id: int, work: dict[str, Any], share: float) -> dict[str, Any]:
    """Algorithm 1 for one label of a build (a chord member: it always answers, so the chord completes)."""
    settings = get_settings()
    label_work = LabelWork.from_json(work)
    progress = SharedProgress(self, job_id, settings.sqlalchemy_url, share, label_work.label, label_work.pairs)
    try:
        result = build_label_models(label_work, settings, progress)
        progress(label_work.pairs, final=True)
        return result
    except TRANSIENT as exc:
        if self.request.retries < (self.max_retries or 0):
            raise
        log.error("model build job %d: label %s failed after %d retries: %s", job_id, label_work.label,
                  self.request.retries, exc)
        return {"label": label_work.label, "error": f"{type(exc).__name__}: {exc}"}
    except Exception as exc:  # noqa: BLE001 - reported on the job; the other labels still build
        log.exception("model build job %d: label %s failed", job_id, label_work.label)
        return {"label": label_work.label, "error": f"{type(exc).__name__}: {exc}"}


@app.task(bind=True, name="worker.tasks.finish_build", acks_late=True, autoretry_for=TRANSIENT,
          retry_backoff=True, retry_backoff_max=60, max_retries=5)
def finish_build_task(self: Task, results: list[dict[str, Any]], job_id: int, params: dict[str, Any],
                      skipped: list[dict[str, str]]) -> dict[str, Any]:
    """The chord's callback: every label's models stored in one transaction."""
    settings = get_settings()
    try:
        return finish_build(job_id, params, settings, results, skipped, JobProgress(self, job_id, settings.sqlalchemy_url))
    except TRANSIENT:
        raise
    except Exception as exc:  # noqa: BLE001 - what the user sees on the job
        log.exception("model build job %d: storing the models failed", job_id)
        fail_job(job_id, settings.sqlalchemy_url, f"{type(exc).__name__}: {exc}")
        return {"job_id": job_id, "status": "failed", "error": str(exc)}


# --- recognition ----------------------------------------------------------------------------------

_index_cache: dict[tuple, Any] = {}


def _index_for(rows: list[ObjectModelRow], blobs: BlobStore) -> ModelIndex:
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
    index: ModelIndex = _index_cache[key]
    # executed grasps' outcomes live on the rows (record_grasp_outcome): rank by them, not the build's
    from worker.perception.grasps import with_statistics

    statistics = {str(r.id): r.grasps or [] for r in rows}
    for indexed in index.models:
        indexed.model.grasps = with_statistics(indexed.model.grasps, statistics.get(str(indexed.model.model_id), []))
    return index


def active_index(db: Session, blobs: BlobStore, study_id: int | None = None) -> tuple[list[ObjectModelRow], ModelIndex]:
    """The active models of a scope and their recognition index (grasps ranked by recorded outcomes)."""
    rows = _active_models(db, study_id)
    return rows, _index_for(rows, blobs)


@app.task(bind=True, name="worker.tasks.recognize", acks_late=True, autoretry_for=TRANSIENT, max_retries=2)
def recognize(self: Task, cloud_sha256: str, filename: str, params: dict[str, Any]) -> dict[str, Any]:
    """Recognise an uploaded cloud against the active models.

    The cloud is ``params["upload"]``, a file the API deletes once it has the answer (else the blob
    ``cloud_sha256``). ``params``: ``study_id`` (None: the global models), ``segment`` (a whole tabletop scene: answer per
    object), ``alpha``, ``open_set``, and ``reply_to``: the API process's reply channel, where the answer
    is pushed (``backend/core/replies.py``) instead of being polled for. Answers ``{"error": ...,
    "status_code": ...}`` for a cloud the library refuses (the API makes it a 422) or no models (409).
    """
    reply_to = params.get("reply_to")
    try:
        answer = recognize_stored(cloud_sha256, filename, params)
    except TRANSIENT as exc:
        if self.request.retries < (self.max_retries or 0):
            raise  # autoretry: the requester keeps waiting, up to its timeout
        log.error("recognition %s failed after %d retries: %s", self.request.id, self.request.retries, exc)
        answer = {"error": f"the recognition worker could not reach the database or blob store ({type(exc).__name__}); "
                           "retry shortly", "status_code": 503}
    except Exception as exc:  # noqa: BLE001 - the requester gets a clear answer rather than a timeout
        log.exception("recognition %s failed", self.request.id)
        answer = {"error": f"the recognition failed on the worker ({type(exc).__name__}: {exc})", "status_code": 422}
    if reply_to and self.request.id:
        send_reply(reply_to, self.request.id, answer)
    return answer


@dataclass(frozen=True)
class RecognitionOptions:
    """How a recognition runs: eq. 8's ``alpha``, the open set's descriptor bar (None: closed set),
    and whether its grasps are planned."""

    alpha: float = 0.5
    max_distance: float | None = None
    plan: bool = True


def recognize_stored(cloud_sha256: str, filename: str, params: dict[str, Any]) -> dict[str, Any]:
    """The recognition itself (also what ``crowdgrasp recognize`` runs in its own process).

    Every answer's grasps are planned (``worker.perception.grasp_planning``) against the query's
    points and the support plane: the tabletop segmentation's with ``segment``, else
    ``params["support_plane"]`` (a table height or ``a b c d``), else none (and the answer's
    ``grasp_planning`` says which corrections were skipped). ``plan=False``: the registered grasps as
    they are (the paper's way; kept for comparison).
    """
    from worker.perception.errors import PerceptionError
    from worker.perception.io import read_cloud
    from worker.perception.recognition import DEFAULT_MAX_DISTANCE

    settings = get_settings()
    blobs = BlobStore(settings.blob_root)
    t0 = time.perf_counter()
    with session_scope(settings.sqlalchemy_url) as db:
        rows = _active_models(db, params.get("study_id"))
        labels_to_objects = {r.id: r.object_id for r in rows}
    if not rows:
        return {"error": "no models have been built yet: run a model build first", "status_code": 409}
    try:
        data = _query_cloud(settings, blobs, cloud_sha256, params.get("upload"))
    except FileNotFoundError:
        # the requester stopped waiting (its timeout) and deleted the upload: nobody reads this answer
        return {"error": "the uploaded cloud is gone: its request was already answered", "status_code": 410}
    try:
        index = _index_for(rows, blobs)
        cloud = read_cloud(data, name=filename)
        options = RecognitionOptions(alpha=float(params.get("alpha", 0.5)),
                                     max_distance=DEFAULT_MAX_DISTANCE if params.get("open_set", True) else None,
                                     plan=bool(params.get("plan", True)))
        if params.get("segment"):
            objects = [_answer(found, labels_to_objects) for found in recognise_scene_planned(cloud, index, options)]
            return jsonable({"objects": objects, "ms": 1000 * (time.perf_counter() - t0)})
        plane = _support_plane(params.get("support_plane"), cloud.points)
        answer = _answer(recognise_planned(cloud, index, options, plane), labels_to_objects)
        return jsonable({**answer, "ms": 1000 * (time.perf_counter() - t0)})
    except PerceptionError as exc:
        return {"error": str(exc), "status_code": 422}
    except ValueError as exc:  # a support_plane the API let through but the library refuses
        return {"error": str(exc), "status_code": 422}


def _support_plane(text: str | None, points: np.ndarray) -> Any:
    from worker.perception.grasp_planning import parse_support_plane

    return parse_support_plane(text, towards=points) if text not in (None, "") else None


def recognise_planned(cloud: Any, index: ModelIndex, options: RecognitionOptions, plane: Any = None) -> dict[str, Any]:
    """One segmented cloud recognised, its grasps planned against it and ``plane`` (a SupportPlane or None)."""
    from worker.perception.cloud import validate
    from worker.perception.grasp_planning import plan_grasps, registrations_for
    from worker.perception.recognition import recognize as recognize_cloud

    cloud = validate(cloud, name="query")
    result = recognize_cloud(cloud, index, alpha=options.alpha, max_distance=options.max_distance, validated=True)
    doc = result.to_dict()
    if not options.plan:
        doc["grasp_planning"] = {"planned": False, "skipped_corrections": ["every correction (plan=false)"]}
        return doc
    t0 = time.perf_counter()
    plan = plan_grasps(cloud.points, registrations_for(cloud, index, result, plane, options.alpha), plane)
    doc["grasps"] = [g.to_dict() for g in plan.kept]
    doc["grasp_planning"] = {"planned": True, **plan.debug(), "ms": 1000 * (time.perf_counter() - t0)}
    return doc


def recognise_scene_planned(scene: Any, index: ModelIndex, options: RecognitionOptions, max_objects: int = 10
                            ) -> list[dict[str, Any]]:
    """A tabletop scene segmented, each object recognised and its grasps planned on the table's plane."""
    from worker.perception.grasp_planning import SupportPlane
    from worker.perception.segmentation import segment_tabletop

    tabletop = segment_tabletop(scene)
    plane = SupportPlane.from_coefficients(tabletop.plane)  # its normal already faces the segments
    return [{**recognise_planned(seg.cloud, index, options, plane), **seg.to_dict()}
            for seg in tabletop.segments[:max_objects]]


def _query_cloud(settings: Settings, blobs: BlobStore, cloud_sha256: str, upload: str | None) -> bytes:
    """The query's bytes: the API's per-request upload file (deleted by the API once it answers), or a
    blob (``crowdgrasp recognize`` and tasks queued before uploads had their own files)."""
    if upload:
        return UploadStore(settings.upload_root).get(upload, cloud_sha256)
    return blobs.get(cloud_sha256)


def _answer(doc: dict[str, Any], labels_to_objects: dict[int, int | None]) -> dict[str, Any]:
    """A recognition document with the model id as the database's id and its canonical object."""
    model_id = int(doc["model_id"]) if doc.get("model_id") not in (None, "") else None
    kept: dict[str, Any] = {k: doc[k] for k in ("label", "score", "candidates", "grasps", "model_to_query", "centroid",
                                "bbox_min", "bbox_max", "points", "reason", "grasp_planning") if k in doc}
    return {**kept, "model_id": model_id,
            "object_id": labels_to_objects.get(model_id) if model_id is not None else None}


# --- evaluation -----------------------------------------------------------------------------------

@app.task(bind=True, name="worker.tasks.evaluate", acks_late=True, autoretry_for=TRANSIENT, max_retries=2)
def evaluate(self: Task, job_id: int) -> dict[str, Any]:
    """The paper's protocol on a study's labelled grasps: ``params`` = ``study_id``, ``iterations``,
    ``train_fraction``, ``seed``. Objects with too few usable records are left out (the result's
    ``left_out``); with none left the job fails with the reason instead of reporting an accuracy."""
    settings = get_settings()
    url = settings.sqlalchemy_url

    def work(params: dict[str, Any]) -> dict[str, Any]:
        progress = JobProgress(self, job_id, url)
        with session_scope(url) as db:
            views = collect_views(db, BlobStore(settings.blob_root), params)
        progress(0.05, f"evaluating on {len(views.items)} records of {len(views.labels)} objects", force=True)
        return evaluation_outcome(job_id, url, params, views)

    return run_job(job_id, settings, work)


def evaluation_outcome(job_id: int, url: str, params: dict[str, Any], views: CollectedViews) -> dict[str, Any]:
    """Run the protocol on the collected views and store its result on the job, or fail the job with
    the plain reason when no object has a training and a test record."""
    from worker.evaluate import EvalConfig, EvaluationRefused
    from worker.evaluate import evaluate as run_protocol

    config = EvalConfig(iterations=int(params.get("iterations", 5)),
                        train_fraction=float(params.get("train_fraction", 0.5)), seed=int(params.get("seed", 0)))
    skipped_views = [{"view": v, "reason": r} for v, r in views.skipped]
    try:
        result = jsonable(run_protocol([(i.view_id, i.label, i.cloud, i.up) for i in views.items], config,
                                       progress=False, also_labels=views.labels, unit="record"))
    except EvaluationRefused as refused:
        reason = str(refused)
        log.info("evaluation job %d refused: %s", job_id, reason)
        with session_scope(url) as db:
            job = job_row(db, job_id)
            job.status, job.finished_at, job.error, job.message = JobStatus.failed, utcnow(), reason, f"refused: {reason}"
            job.result = {"refused": reason, "views_needed": refused.needed, "test_views": 0,
                          "left_out": [o.to_dict("record") for o in refused.left_out], "skipped_views": skipped_views}
        return {"job_id": job_id, "status": "failed", "error": reason}
    result["skipped_views"] = skipped_views
    with session_scope(url) as db:
        job = job_row(db, job_id)
        job.status, job.progress, job.finished_at, job.result = JobStatus.succeeded, 1.0, utcnow(), result
        job.message = evaluation_message(result)
    return {"job_id": job_id, "status": "succeeded"}


def evaluation_message(result: dict[str, Any]) -> str:
    """The job's one line: the accuracy, over what, and which objects were left out."""
    from worker.evaluate import plural

    line = (f"accuracy {result['accuracy_mean']:.3f} ± {result['accuracy_std']:.3f} over "
            f"{plural(result['test_views'], 'test record')} of {plural(result['objects'], 'object')}")
    left_out = result.get("left_out") or []
    if left_out:
        line += f"; left out {plural(len(left_out), 'object')} with too few records: " + "; ".join(
            o["reason"] for o in left_out)
    return line
