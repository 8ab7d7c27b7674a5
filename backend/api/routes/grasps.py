"""Grasp records: uploaded by bridges, browsed by researchers, labelled by participants."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import APIRouter, File, Form, Header, Query, Response, UploadFile
from pydantic import ValidationError
from sqlalchemy import func, select

from backend.api import access
from backend.api.deps import (
    BlobsDep,
    CurrentRobot,
    ItemId,
    OptionalRobot,
    OptionalUser,
    SessionDep,
    SettingsDep,
    get_or_404,
    is_staff,
    not_logged_in,
)
from backend.api.responses import attachment
from backend.core.blobstore import BlobCorrupt
from backend.models import CanonicalObject, Grasp, RobotSession, SessionStatus, User
from backend.schemas import AwareDatetime, GraspMetadata, GraspOut, GraspPage, GraspUpdate
from backend.services import grasps as grasp_service
from backend.services import objects as object_service
from backend.services import sessions
from backend.services.errors import ServiceError, forbidden
from backend.services.wanted import award_bonus
from worker.perception.io import pcd_bytes, ply_bytes, read_cloud

router = APIRouter(prefix="/grasps", tags=["grasps"])


def _visible_grasp(db: SessionDep, grasp_id: int, user: User | None) -> Grasp:
    """Participants: grasps of their own sessions; staff: those of their studies and those of no study."""
    grasp: Grasp = get_or_404(db, Grasp, grasp_id, "grasp")
    if user is None:
        raise not_logged_in()
    if not is_staff(user):
        owner = db.scalar(select(RobotSession.user_id).where(RobotSession.id == grasp.session_id))
        if owner != user.id:
            raise access.not_found(f"grasp {grasp_id}")
    else:
        access.require_row_access(db, user, grasp.study_id, f"grasp {grasp_id}")
    return grasp


@router.post("", response_model=GraspOut, status_code=201,
             responses={200: {"model": GraspOut, "description": "Already stored under this Idempotency-Key"}})
async def upload_grasp(
    response: Response,
    robot: CurrentRobot,
    db: SessionDep,
    blobs: BlobsDep,
    settings: SettingsDep,
    cloud: Annotated[UploadFile, File(description="The segmented object cloud, PCD or PLY, metres, robot base frame.")],
    metadata: Annotated[str, Form(description="JSON object: the grasp record (see GraspMetadata).")],
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key")] = None,
) -> Grasp:
    """Store one grasp record (bridges, robot token). Stored whole or not at all; a repeated
    `Idempotency-Key` answers 200 with the record already stored, so retries never duplicate."""
    key = grasp_service.check_idempotency_key(idempotency_key)
    try:
        parsed = GraspMetadata.model_validate(json.loads(metadata))
    except json.JSONDecodeError as exc:
        raise ServiceError(422, f"metadata: not valid JSON ({exc.msg} at position {exc.pos})") from exc
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "metadata"
        raise ServiceError(422, f"metadata.{where}: {first['msg']}") from exc
    data = await cloud.read(settings.max_upload_bytes + 1)
    if len(data) > settings.max_upload_bytes:
        raise ServiceError(413, f"cloud: larger than the {settings.max_upload_bytes} byte limit")
    grasp, created = grasp_service.store_grasp(db, blobs, robot, parsed, data, cloud.filename, key, settings)
    db.commit()
    if not created:
        response.status_code = 200
    return grasp


@router.get("", response_model=GraspPage)
def list_grasps(
    db: SessionDep,
    user: OptionalUser,
    study_id: ItemId | None = None,
    session_id: ItemId | None = None,
    robot_id: ItemId | None = None,
    object_id: ItemId | None = None,
    label: Annotated[str | None, Query(max_length=200)] = None,
    success: bool | None = None,
    unlabelled: bool = False,
    since: Annotated[AwareDatetime | None, Query(description="Captured at or after (with a time zone).")] = None,
    until: Annotated[AwareDatetime | None, Query(description="Captured before (with a time zone).")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2_147_483_647)] = 0,
) -> GraspPage:
    """Grasp records, newest first, filtered and paged (`total` counts every match). Participants see
    their own; researchers those of their studies and those of no study (imported without a study);
    admins all. `label` matches the crowd label case-insensitively; `since`/`until` bound `captured_at`."""
    if user is None:
        raise not_logged_in()
    query = select(Grasp)
    if not is_staff(user):
        query = query.join(RobotSession, RobotSession.id == Grasp.session_id).where(RobotSession.user_id == user.id)
    else:
        query = query.where(access.visible_study_clause(Grasp.study_id, user))
    if since is not None:
        query = query.where(Grasp.captured_at >= since)
    if until is not None:
        query = query.where(Grasp.captured_at < until)
    for column, value in ((Grasp.study_id, study_id), (Grasp.session_id, session_id), (Grasp.robot_id, robot_id),
                          (Grasp.object_id, object_id), (Grasp.success, success)):
        if value is not None:
            query = query.where(column == value)
    if label is not None:
        query = query.where(func.lower(Grasp.raw_label) == label.strip().lower())
    if unlabelled:
        query = query.where(Grasp.raw_label.is_(None))
    total = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    items = list(db.scalars(query.order_by(Grasp.id.desc()).limit(limit).offset(offset)))
    return GraspPage(items=[GraspOut.model_validate(g) for g in items], total=total, limit=limit, offset=offset)


@router.get("/{grasp_id}", response_model=GraspOut)
def read_grasp(grasp_id: ItemId, db: SessionDep, user: OptionalUser) -> Grasp:
    """One grasp record."""
    return _visible_grasp(db, grasp_id, user)


def _cloud_bytes(grasp: Grasp, blobs: BlobsDep) -> bytes:
    try:
        return blobs.get(grasp.cloud_sha256)
    except FileNotFoundError as exc:
        raise ServiceError(410, f"grasp {grasp.id}: its cloud file is missing from the blob store") from exc
    except BlobCorrupt as exc:
        raise ServiceError(410, f"grasp {grasp.id}: its cloud file failed its sha256 check") from exc


@router.get("/{grasp_id}/cloud.pcd", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "PCD file"}})
def grasp_cloud_pcd(grasp_id: ItemId, db: SessionDep, user: OptionalUser, blobs: BlobsDep) -> Response:
    """The segmented cloud as PCD: the uploaded file byte for byte (sha256 in `X-Content-SHA256`), or,
    for a PLY upload, converted to binary PCD."""
    grasp = _visible_grasp(db, grasp_id, user)
    data = _cloud_bytes(grasp, blobs)
    if grasp.cloud_format != "pcd":
        data = pcd_bytes(read_cloud(data, fmt=grasp.cloud_format))
    return Response(data, media_type="application/octet-stream", headers={
        "Content-Disposition": attachment(f"grasp-{grasp.id}.pcd"), "X-Content-SHA256": grasp.cloud_sha256})


@router.get("/{grasp_id}/cloud.ply", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "PLY file"}})
def grasp_cloud_ply(grasp_id: ItemId, db: SessionDep, user: OptionalUser, blobs: BlobsDep) -> Response:
    """The segmented cloud as binary PLY with vertex colours."""
    grasp = _visible_grasp(db, grasp_id, user)
    data = _cloud_bytes(grasp, blobs)
    if grasp.cloud_format != "ply":
        data = ply_bytes(read_cloud(data, fmt=grasp.cloud_format))
    return Response(data, media_type="application/octet-stream",
                    headers={"Content-Disposition": attachment(f"grasp-{grasp.id}.ply")})


@router.patch("/{grasp_id}", response_model=GraspOut)
def update_grasp(grasp_id: ItemId, body: GraspUpdate, db: SessionDep, settings: SettingsDep, user: OptionalUser,
                 robot: OptionalRobot) -> Grasp:
    """Change a grasp record.

    - the participant: `raw_label`, only while their session is live;
    - the robot that recorded it: `raw_label`, `placement_section`, `placement_hit`;
    - a researcher: any field, including `object_id` (the canonical object).
    """
    if user is None and robot is None:
        raise not_logged_in()
    grasp: Grasp = get_or_404(db, Grasp, grasp_id, "grasp")
    changes = body.model_dump(exclude_unset=True)
    if robot is not None and user is None:
        if robot.id != grasp.robot_id:
            raise access.not_found(f"grasp {grasp_id}")
        allowed = {"raw_label", "placement_section", "placement_hit"}
    elif user is not None and is_staff(user):
        access.require_row_access(db, user, grasp.study_id, f"grasp {grasp_id}")
        allowed = set(changes)
    else:
        assert user is not None
        session = db.get(RobotSession, grasp.session_id) if grasp.session_id else None
        if session is None or session.user_id != user.id:
            raise access.not_found(f"grasp {grasp_id}")
        sessions.end_if_time_up(db, session, settings)
        if session.status != SessionStatus.live:
            db.commit()
            raise ServiceError(409, f"session {session.id} has ended; labels can be set only during the session")
        allowed = {"raw_label"}
    refused = set(changes) - allowed
    if refused:
        raise forbidden(f"you may not change {', '.join(sorted(refused))} of grasp {grasp_id}")
    if "object_id" in changes and changes["object_id"] is not None:
        target = db.get(CanonicalObject, changes["object_id"])
        if target is None or target.study_id != grasp.study_id:  # only the record's own study's objects
            raise ServiceError(404, f"object {changes['object_id']} not found among the objects of this record's study")
    if "success" in changes and changes["success"] is None:
        raise ServiceError(422, "success cannot be null")
    for key, value in changes.items():
        setattr(grasp, key, value)
    if "raw_label" in changes and "object_id" not in changes and grasp.object_id is None:
        grasp.object_id = object_service.object_for_label(db, grasp.study_id, grasp.raw_label)
    award_bonus(db, grasp, settings)
    db.commit()
    return grasp
