"""Model builds, jobs, object models, recognition and evaluation: the worker's work, over REST.

The web process never imports the perception library: it enqueues Celery tasks by name and reads
their results from the job rows (or, for recognition, waits for the answer).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Request, Response, UploadFile, status
from sqlalchemy import select

from backend.api.deps import BlobsDep, CurrentUser, ItemId, ResearcherUser, SessionDep, SettingsDep, get_or_404
from backend.core.blobstore import BlobCorrupt
from backend.core.celery_app import QUEUE_BUILDS, QUEUE_RECOGNITION, get_celery
from backend.models import Job, JobKind, ObjectModelRow, Study
from backend.schemas import EvaluationIn, JobOut, ModelBuildIn, ModelOut, RecognitionOut
from backend.services.errors import ServiceError
from backend.services.grasps import validate_cloud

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
    `GET /jobs/{id}` for its progress. The previous models stay active until the build succeeds."""
    if body.study_id is not None:
        get_or_404(db, Study, body.study_id, "study")
    job = Job(kind=JobKind.model_build, params=body.model_dump(), created_by=user.id)
    return _enqueue(request, db, job, "worker.tasks.build_models", QUEUE_BUILDS)


@router.get("/jobs/{job_id}", response_model=JobOut)
def read_job(job_id: ItemId, _: ResearcherUser, db: SessionDep) -> Job:
    """A job's state (queued, running, succeeded, failed), progress (0–1), message and result."""
    return get_or_404(db, Job, job_id, "job")


@router.get("/models", response_model=list[ModelOut])
def list_models(_: CurrentUser, db: SessionDep, study_id: ItemId | None = None, label: str | None = None,
                include_retired: bool = False) -> list[ObjectModelRow]:
    """The object models: active ones (those recognition uses) unless `include_retired=true`."""
    query = select(ObjectModelRow).order_by(ObjectModelRow.label, ObjectModelRow.id)
    if not include_retired:
        query = query.where(ObjectModelRow.active.is_(True))
    if study_id is not None:
        query = query.where(ObjectModelRow.study_id == study_id)
    if label is not None:
        query = query.where(ObjectModelRow.label == label[:200])
    return list(db.scalars(query))


@router.get("/models/{model_id}", response_model=ModelOut)
def read_model(model_id: ItemId, _: CurrentUser, db: SessionDep) -> ObjectModelRow:
    """One object model with its source views and grasps."""
    return get_or_404(db, ObjectModelRow, model_id, "model")


@router.get("/models/{model_id}/cloud.ply", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "PLY file"}})
def model_cloud(model_id: ItemId, _: CurrentUser, db: SessionDep, blobs: BlobsDep) -> Response:
    """The merged model cloud as binary PLY with vertex colours (model frame, metres)."""
    import io

    import numpy as np

    from worker.perception.cloud import Cloud
    from worker.perception.io import ply_bytes

    row: ObjectModelRow = get_or_404(db, ObjectModelRow, model_id, "model")
    try:
        archive = np.load(io.BytesIO(blobs.get(row.blob_sha256)), allow_pickle=False)
        points = archive["points"].astype(np.float64)
        colors = np.clip(archive["colors"], 0, 1).astype(np.float64) if "colors" in archive else None
    except (FileNotFoundError, BlobCorrupt, KeyError, ValueError) as exc:
        raise ServiceError(410, f"model {model_id}: its stored cloud is missing or unreadable") from exc
    return Response(ply_bytes(Cloud(points, colors)), media_type="application/octet-stream",
                    headers={"Content-Disposition": f'attachment; filename="model-{row.id}-{row.label}.ply"'})


@router.post("/recognitions", response_model=RecognitionOut)
async def recognise(
    request: Request,
    _: CurrentUser,
    blobs: BlobsDep,
    settings: SettingsDep,
    cloud: Annotated[UploadFile, File(description="A segmented object cloud, or with segment=true a whole tabletop scene; PCD or PLY, metres.")],
    segment: Annotated[bool, Form(description="Segment a whole scene and answer per object.")] = False,
    study_id: Annotated[int | None, Form(ge=1, le=2_147_483_647, description="Use this study's models instead of the global ones.")] = None,
    alpha: Annotated[float, Form(ge=0, le=1, description="Weight of the distance error in s_err.")] = 0.5,
    open_set: Annotated[bool, Form(description='Answer "unknown" for a cloud that resembles no model (the default); '
                                               "false: always the nearest model, as the paper's closed-set evaluation.")] = True,
) -> dict:
    """Recognise an object: its label (or "unknown"), the model, a score and the candidates, and the
    model's grasps transformed into the query cloud's frame, best success rate first: what a robot
    needs to pick it up. With `segment=true`, one such answer per object in the scene, with centroid
    and bounding box."""
    import asyncio

    data = await cloud.read(settings.max_upload_bytes + 1)
    if len(data) > settings.max_upload_bytes:
        raise ServiceError(413, f"cloud: larger than the {settings.max_upload_bytes} byte limit")
    validate_cloud(data, cloud.filename, settings)
    digest = blobs.put(data)
    params = {"study_id": study_id, "segment": segment, "alpha": alpha, "open_set": open_set}
    celery = get_celery(settings)

    def ask() -> dict:
        try:
            pending = celery.send_task("worker.tasks.recognize", args=[digest, cloud.filename or "cloud", params],
                                       queue=QUEUE_RECOGNITION)
            return pending.get(timeout=settings.recognition_timeout_seconds, interval=0.02)
        except Exception as exc:  # no broker or no worker in time
            raise ServiceError(503, f"no recognition worker answered within {settings.recognition_timeout_seconds:.0f} s "
                                    f"({type(exc).__name__}); retry shortly") from exc

    answer = await asyncio.to_thread(ask)
    if "error" in answer:
        raise ServiceError(int(answer.get("status_code", 422)), f"cloud: {answer['error']}" if answer.get(
            "status_code", 422) == 422 else answer["error"])
    return answer


@router.post("/evaluations", response_model=JobOut, status_code=status.HTTP_202_ACCEPTED)
def start_evaluation(body: EvaluationIn, request: Request, user: ResearcherUser, db: SessionDep) -> Job:
    """Run the paper's protocol on a study's labelled grasps (researcher): per object a random
    train/test split, build models from the training views, recognise the test views, repeat."""
    get_or_404(db, Study, body.study_id, "study")
    job = Job(kind=JobKind.evaluation, params=body.model_dump(), created_by=user.id)
    return _enqueue(request, db, job, "worker.tasks.evaluate", QUEUE_BUILDS)


@router.get("/evaluations/{job_id}", response_model=JobOut)
def read_evaluation(job_id: ItemId, _: ResearcherUser, db: SessionDep) -> Job:
    """An evaluation: `result` holds accuracy_mean, accuracy_std, iterations, confusion
    (labels, matrix), models_per_object and timing once `status` is succeeded."""
    job: Job = get_or_404(db, Job, job_id, "evaluation")
    if job.kind != JobKind.evaluation:
        raise ServiceError(404, f"evaluation {job_id} not found (job {job_id} is a {job.kind.value})")
    return job
