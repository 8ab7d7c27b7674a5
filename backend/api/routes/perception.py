"""Model builds, jobs, object models, recognition and evaluation: the worker's work, over REST.

The web process never imports the perception library: it enqueues Celery tasks by name and reads
their results from the job rows (or, for recognition, waits for the answer).
"""

from __future__ import annotations

import asyncio
import hashlib
import math
import time
import uuid
from typing import Annotated

from fastapi import APIRouter, File, Form, Request, Response, UploadFile, status
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.api import access, guards
from backend.api.capacity import overloaded, recognitions_busy
from backend.api.deps import (
    BlobsDep,
    CurrentUser,
    ItemId,
    ResearcherUser,
    SessionDep,
    SettingsDep,
    get_or_404,
    release_request_capacity,
)
from backend.api.responses import attachment
from backend.api.upload_quota import charge_upload
from backend.core.blobstore import BlobCorrupt, UploadStore
from backend.core.celery_app import QUEUE_BUILDS, QUEUE_RECOGNITION, get_celery
from backend.core.config import Settings
from backend.models import Job, JobKind, ObjectModelRow, User
from backend.schemas import EvaluationIn, GraspOutcomeIn, GraspStats, JobOut, ModelBuildIn, ModelOut, RecognitionOut
from backend.services.errors import ServiceError
from backend.services.evaluations import queued_message, require_evaluable
from backend.services.grasps import validate_cloud
from backend.services.object_models import grasp_stats, record_grasp_outcome

router = APIRouter(tags=["perception"])


def _enqueue(request: Request, db: SessionDep, job: Job, task: str, queue: str) -> Job:
    db.add(job)
    db.commit()
    try:
        result = get_celery(request.app.state.settings).send_task(task, args=[job.id], queue=queue)
    except Exception as exc:  # the broker is down: say so, and don't leave a job that will never run
        db.delete(job)
        db.commit()
        raise ServiceError(503, f"the job queue is unavailable ({type(exc).__name__}); retry shortly") from exc
    job.celery_id = result.id
    db.commit()
    return job


@router.post("/model-builds", response_model=JobOut, status_code=status.HTTP_202_ACCEPTED)
def start_model_build(body: ModelBuildIn, request: Request, user: ResearcherUser, db: SessionDep) -> Job:
    """Build object models from the grasp records (researcher). Answers 202 with the job; poll
    `GET /jobs/{id}` for its progress. The previous models stay active until the build succeeds.
    Researchers build one of their studies (`study_id`); a global build over every grasp is admin-only."""
    if body.study_id is not None:
        access.require_study_access(db, user, body.study_id)
    else:
        access.require_global_scope(user, "a model build")
    job = Job(kind=JobKind.model_build, params=body.model_dump(), created_by=user.id)
    return _enqueue(request, db, job, "worker.tasks.build_models", QUEUE_BUILDS)


@router.get("/jobs/{job_id}", response_model=JobOut)
def read_job(job_id: ItemId, user: ResearcherUser, db: SessionDep) -> Job:
    """A job's state (queued, running, succeeded, failed), progress (0–1), message and result (staff of
    the job's study; a job over every study: any researcher)."""
    job: Job = get_or_404(db, Job, job_id, "job")
    access.require_job_access(db, user, job.id, job.params)
    return job


@router.get("/models", response_model=list[ModelOut])
def list_models(user: ResearcherUser, db: SessionDep, study_id: ItemId | None = None, label: str | None = None,
                include_retired: bool = False) -> list[ModelOut]:
    """The object models: active ones (those recognition uses) unless `include_retired=true`; those of
    the caller's studies and the global ones (no study); admins all."""
    query = select(ObjectModelRow).order_by(ObjectModelRow.label, ObjectModelRow.id).where(
        access.visible_study_clause(ObjectModelRow.study_id, user))
    if not include_retired:
        query = query.where(ObjectModelRow.active.is_(True))
    if study_id is not None:
        query = query.where(ObjectModelRow.study_id == study_id)
    if label is not None:
        query = query.where(ObjectModelRow.label == label[:200])
    return [_model_out(row) for row in db.scalars(query)]


def _model_out(row: ObjectModelRow) -> ModelOut:
    return ModelOut.model_validate(row).model_copy(update={"grasp_stats": GraspStats(**grasp_stats(row.grasps or []))})


def _visible_model(db: Session, user: User, model_id: int) -> ObjectModelRow:
    row: ObjectModelRow = get_or_404(db, ObjectModelRow, model_id, "model")
    access.require_row_access(db, user, row.study_id, f"model {model_id}")
    return row


@router.get("/models/{model_id}", response_model=ModelOut)
def read_model(model_id: ItemId, user: ResearcherUser, db: SessionDep) -> ModelOut:
    """One object model with its source views, its grasps in the model frame (attempts, successes,
    success rate each) and `grasp_stats` (totals and the best grasp's index)."""
    return _model_out(_visible_model(db, user, model_id))


@router.post("/models/{model_id}/grasp-outcomes", response_model=ModelOut, dependencies=[guards.ModelOutcomeCaller])
def add_grasp_outcome(model_id: ItemId, body: GraspOutcomeIn, db: SessionDep) -> ModelOut:
    """Record one executed attempt of a model's grasp (and whether it held): its attempts and successes
    grow, and recognitions rank the model's grasps by them from then on. The robot that executed it
    reports it with its robot token (any robot running one of the model's study's conditions); the
    study's staff may record a correction with their login. 404 names a grasp the model lacks."""
    row: ObjectModelRow = get_or_404(db, ObjectModelRow, model_id, "model")
    record_grasp_outcome(db, model_id, body.grasp_id, body.success)
    db.commit()
    db.refresh(row)
    return _model_out(row)


@router.get("/models/{model_id}/cloud.ply", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "PLY file"}})
def model_cloud(model_id: ItemId, user: ResearcherUser, db: SessionDep, blobs: BlobsDep) -> Response:
    """The merged model cloud as binary PLY with vertex colours (model frame, metres)."""
    import io

    import numpy as np

    from worker.perception.cloud import Cloud
    from worker.perception.io import ply_bytes

    row = _visible_model(db, user, model_id)
    try:
        archive = np.load(io.BytesIO(blobs.get(row.blob_sha256)), allow_pickle=False)
        points = archive["points"].astype(np.float64)
        colors = np.clip(archive["colors"], 0, 1).astype(np.float64) if "colors" in archive else None
    except (FileNotFoundError, BlobCorrupt, KeyError, ValueError) as exc:
        raise ServiceError(410, f"model {model_id}: its stored cloud is missing or unreadable") from exc
    return Response(ply_bytes(Cloud(points, colors)), media_type="application/octet-stream",
                    headers={"Content-Disposition": attachment(f"model-{row.id}-{row.label}.ply", f"model-{row.id}.ply")})


def _active_model_count(db: Session, study_id: int | None) -> int:
    scope = ObjectModelRow.study_id.is_(None) if study_id is None else ObjectModelRow.study_id == study_id
    return db.scalar(select(func.count()).select_from(ObjectModelRow).where(ObjectModelRow.active.is_(True), scope)) or 0


#: Uploads older than this many recognition timeouts were left by a process that died waiting.
UPLOAD_STALE_TIMEOUTS = 4
#: How often (seconds) a process looks for such uploads.
UPLOAD_SWEEP_EVERY_S = 60.0


def _check(data: bytes, filename: str | None, settings: Settings) -> str:
    """Parse and check the upload (CPU work: run in a thread); its sha256, for the worker to verify."""
    validate_cloud(data, filename, settings)
    return hashlib.sha256(data).hexdigest()


def _upload_store(request: Request, settings: Settings) -> UploadStore:
    """This process's store of recognition uploads, swept of stale ones at most once a minute."""
    state = request.app.state
    store = getattr(state, "recognition_uploads", None)
    if store is None:
        store = state.recognition_uploads = UploadStore(settings.upload_root)
        state.recognition_uploads_swept = 0.0
    if time.monotonic() - state.recognition_uploads_swept > UPLOAD_SWEEP_EVERY_S:
        state.recognition_uploads_swept = time.monotonic()
        store.sweep(UPLOAD_STALE_TIMEOUTS * settings.recognition_timeout_seconds)
    return store


@router.post("/recognitions", response_model=RecognitionOut,
             responses={409: {"description": "No active models in the scope"},
                        503: {"description": "At capacity or no worker answered in time; see Retry-After"}})
async def recognise(
    request: Request,
    user: CurrentUser,
    db: SessionDep,
    settings: SettingsDep,
    cloud: Annotated[UploadFile, File(description="A segmented object cloud, or with segment=true a whole tabletop scene; PCD or PLY, metres.")],
    segment: Annotated[bool, Form(description="Segment a whole scene and answer per object.")] = False,
    study_id: Annotated[int | None, Form(ge=1, le=2_147_483_647, description="Use this study's models instead of the global ones.")] = None,
    alpha: Annotated[float, Form(ge=0, le=1, description="Weight of the distance error in s_err.")] = 0.5,
    open_set: Annotated[bool, Form(description='Answer "unknown" for a cloud that resembles no model (the default); '
                                               "false: always the nearest model, as the paper's closed-set evaluation.")] = True,
    support_plane: Annotated[str | None, Form(max_length=200, description=(
        "The plane the object rests on, in the cloud's frame: one number (a table height, +z up) or four, "
        "`a b c d` (a x + b y + c z + d = 0). Grasps are raised clear of it and dropped when in it. "
        "With `segment=true` the segmentation's table plane is used instead."))] = None,
    plan: Annotated[bool, Form(description="Plan the grasps against the query (the default); false: the model's "
                                           "grasps as the registration carries them, uncorrected.")] = True,
) -> dict:
    """Recognise an object: its label (or "unknown"), the model, a score and the candidates, and the
    object's grasps ready to execute in the query cloud's frame, best first: each corrected against the
    query's points (upright, levelled, centred on them, clear of the support plane, over its footprint),
    with its pre-grasp, approach direction, opening, rest pose and statistics; `grasp_planning` says why
    each was kept or dropped. What a robot needs to pick it up: execute the first grasp the arm reaches.
    With `segment=true`, one such answer per object in the scene, with centroid and bounding box, its
    grasps planned on the segmented table.

    The cloud is not kept: the worker reads it from a file deleted once the request is answered,
    whatever the answer. A guest account may upload at most `CROWDGRASP_GUEST_UPLOAD_MAX_BYTES` in
    all (403 beyond, saying so).

    Refused before any work is queued: 422 for a cloud that cannot be read or checked, 409 when the
    scope has no active models, 404 for a `study_id` of a study that is not the caller's. Each API
    process waits on at most `CROWDGRASP_RECOGNITION_MAX_IN_FLIGHT` recognitions at once; beyond that
    it answers 503 with `Retry-After` at once, as it does when no worker answers within
    `CROWDGRASP_RECOGNITION_TIMEOUT_SECONDS`."""
    if support_plane is not None:
        support_plane = _checked_plane(support_plane)
    if study_id is not None:
        # A study's models are its researchers' data, like its grasps: 404 unknown or someone else's.
        await run_in_threadpool(access.require_study_access, db, user, study_id)
    state = request.app.state
    if state.recognitions_in_flight >= settings.recognition_max_in_flight:
        return overloaded(recognitions_busy(settings.recognition_max_in_flight))  # type: ignore[return-value]
    state.recognitions_in_flight += 1
    try:
        return await _recognise(request, db, user, settings, cloud, {
            "study_id": study_id, "segment": segment, "alpha": alpha, "open_set": open_set,
            "support_plane": support_plane, "plan": plan})
    finally:
        state.recognitions_in_flight -= 1


def _checked_plane(text: str) -> str:
    """``support_plane`` as the worker parses it: one finite number or four with (a, b, c) not zero."""
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        values = []
    finite = all(math.isfinite(v) for v in values)
    if not finite or len(values) not in (1, 4) or (len(values) == 4 and not any(values[:3])):
        raise ServiceError(422, f"support_plane: {text[:60]!r} is not a plane: give a table height (one number, +z up) "
                                "or four numbers a b c d (a x + b y + c z + d = 0)")
    return " ".join(repr(v) for v in values)


async def _recognise(request: Request, db: Session, user: User, settings: Settings, cloud: UploadFile,
                     params: dict) -> dict:
    data = await cloud.read(settings.max_upload_bytes + 1)
    if len(data) > settings.max_upload_bytes:
        raise ServiceError(413, f"cloud: larger than the {settings.max_upload_bytes} byte limit")
    # before parsing: a refused upload cost its bytes too
    await run_in_threadpool(charge_upload, db, user, len(data), settings)
    digest = await run_in_threadpool(_check, data, cloud.filename, settings)
    if await run_in_threadpool(_active_model_count, db, params["study_id"]) == 0:
        scope = f"study {params['study_id']}" if params["study_id"] is not None else "the global scope"
        raise ServiceError(409, f"no models have been built yet for {scope}: run a model build first")
    # Waiting for the worker needs neither a connection nor an admission place.
    await release_request_capacity(request, db)

    replies = request.app.state.replies
    task_id = str(uuid.uuid4())
    timeout = settings.recognition_timeout_seconds
    uploads = _upload_store(request, settings)
    # The worker reads the cloud from a file of this request only; it goes once the request is answered.
    await run_in_threadpool(uploads.put, task_id, data)
    answer_arrives = replies.expect(task_id)

    def enqueue() -> None:
        # No result is stored: the worker pushes the answer to this process's reply channel.
        get_celery(settings).send_task("worker.tasks.recognize", task_id=task_id, queue=QUEUE_RECOGNITION,
                                       args=[digest, cloud.filename or "cloud",
                                             {**params, "reply_to": replies.address, "upload": task_id}],
                                       ignore_result=True, expires=timeout)

    try:
        try:
            await run_in_threadpool(enqueue)
        except Exception as exc:  # the broker is down
            raise ServiceError(503, f"the recognition queue is unavailable ({type(exc).__name__}); retry shortly") from exc
        try:
            answer = await asyncio.wait_for(answer_arrives, timeout=timeout)
        except TimeoutError as exc:
            raise ServiceError(503, f"no recognition worker answered within {timeout:.0f} s; retry shortly") from exc
    finally:
        replies.forget(task_id)
        await run_in_threadpool(uploads.delete, task_id)
    if "error" in answer:
        code = int(answer.get("status_code", 422))
        raise ServiceError(code, f"cloud: {answer['error']}" if code == 422 else answer["error"])
    return answer


@router.post("/evaluations", response_model=JobOut, status_code=status.HTTP_202_ACCEPTED,
             responses={409: {"description": "No object of the study has enough labelled records of successful "
                                             "pickups (2: one to train on, one to test); the detail names each "
                                             "object, its records and how many it needs"}})
def start_evaluation(body: EvaluationIn, request: Request, user: ResearcherUser, db: SessionDep) -> Job:
    """Run the paper's protocol on a study's labelled grasps (researcher): per object a random
    train/test split, build models from the training views, recognise the test views, repeat. The
    study's owner, members and admins.

    Every object needs at least 2 labelled records of successful pickups, one to train on and one to
    test, whatever `train_fraction`. Objects with fewer are left out (the queued job's `message` names
    them, the result's `left_out` too); when no object has enough the request is refused with 409 and
    nothing is queued: an evaluation with no test view has no accuracy."""
    access.require_study_access(db, user, body.study_id)
    scope = require_evaluable(db, body.study_id)
    job = Job(kind=JobKind.evaluation, params=body.model_dump(), created_by=user.id, message=queued_message(scope))
    return _enqueue(request, db, job, "worker.tasks.evaluate", QUEUE_BUILDS)


@router.get("/evaluations/{job_id}", response_model=JobOut)
def read_evaluation(job_id: ItemId, user: ResearcherUser, db: SessionDep) -> Job:
    """An evaluation: `result` holds accuracy_mean, accuracy_std, iterations, confusion
    (labels, matrix), models_per_object, timing, `test_views` and `left_out` (objects with too few
    usable records, each with `object`, `views`, `needed` and `reason`) once `status` is succeeded.
    An evaluation the worker refused (no object had a usable training and test record) has `status`
    failed, the reason in `error`, and `result` with `refused` (the same reason) and `left_out`."""
    job: Job = get_or_404(db, Job, job_id, "evaluation")
    if job.kind != JobKind.evaluation:
        raise ServiceError(404, f"evaluation {job_id} not found (job {job_id} is a {job.kind.value})")
    access.require_job_access(db, user, job.id, job.params, "evaluation")
    return job
