"""Storing grasp records: validate the cloud, store it content-addressed, insert the row, all or nothing."""

from __future__ import annotations

import logging
from datetime import timedelta

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from backend.core.blobstore import BlobStore
from backend.core.config import Settings
from backend.models import Grasp, Robot, RobotSession
from backend.schemas import GraspMetadata
from backend.services.errors import ServiceError, conflict
from backend.services.objects import object_for_label
from backend.services.wanted import award_bonus
from worker.perception.cloud import Cloud, validate
from worker.perception.errors import CloudError
from worker.perception.io import ReadLimits, detect_format, read_cloud

log = logging.getLogger(__name__)


def validate_cloud(data: bytes, filename: str | None, settings: Settings) -> tuple[str, Cloud]:
    """Parse an upload with the perception library's reader (NumPy only: no Open3D in the web process)
    and check it is a plausible cloud; raises CloudError naming the problem. Returns (format, cloud).

    The reader checks what the header declares against the configured limits before reading data,
    so a hostile header is refused in milliseconds."""
    name = filename or "cloud"
    fmt = detect_format(data, name)
    limits = ReadLimits(max_points=settings.max_cloud_points, max_decoded_bytes=settings.max_cloud_decoded_bytes)
    cloud = read_cloud(data, fmt=fmt, name=name, limits=limits)
    if len(cloud) > settings.max_cloud_points:
        raise CloudError(f"{name}: {len(cloud)} points; at most {settings.max_cloud_points} are accepted", "too_many")
    checked = validate(cloud, require_color=False, max_extent_m=settings.max_cloud_extent_m,
                       min_points=settings.min_cloud_points, name=name)
    return fmt, checked


def session_at(db: Session, robot: Robot, metadata: GraspMetadata, settings: Settings) -> RobotSession:
    """The session that was live on ``robot`` when the grasp was captured."""
    skew = timedelta(seconds=settings.capture_clock_skew_seconds)
    at = metadata.captured_at
    query = select(RobotSession).where(
        RobotSession.robot_id == robot.id, RobotSession.started_at <= at + skew,
        or_(RobotSession.ended_at.is_(None), RobotSession.ended_at >= at - skew),
    ).order_by(RobotSession.started_at.desc())
    session = db.scalars(query).first()
    if session is None:
        raise conflict(f"no session was live on robot {robot.id} at captured_at {at.isoformat()}")
    if metadata.session_id is not None and metadata.session_id != session.id:
        raise conflict(f"session_id {metadata.session_id} was not live on robot {robot.id} at captured_at; "
                       f"session {session.id} was")
    return session


def store_grasp(db: Session, blobs: BlobStore, robot: Robot, metadata: GraspMetadata, data: bytes,
                filename: str | None, idempotency_key: str | None, settings: Settings) -> tuple[Grasp, bool]:
    """Returns (grasp, created). A repeated idempotency key returns the stored record unchanged."""
    if idempotency_key is not None:
        existing = db.scalar(select(Grasp).where(Grasp.robot_id == robot.id, Grasp.idempotency_key == idempotency_key))
        if existing is not None:
            return existing, False
    fmt, cloud = validate_cloud(data, filename, settings)
    session = session_at(db, robot, metadata, settings)
    # The blob goes first: a row never points at a missing file. An orphan blob (row insert failed)
    # is harmless and re-used by the retry, since names are content hashes.
    digest = blobs.put(data)
    grasp = Grasp(
        session_id=session.id, study_id=session.study_id, robot_id=robot.id, source="robot",
        idempotency_key=idempotency_key, captured_at=metadata.captured_at, raw_label=metadata.raw_label,
        object_id=object_for_label(db, session.study_id, metadata.raw_label), cloud_sha256=digest, cloud_format=fmt,
        cloud_points=len(cloud), cloud_has_color=cloud.colors is not None, sensor_frame=metadata.sensor_frame,
        camera_pose=metadata.camera_pose.model_dump() if metadata.camera_pose else None,
        gripper_pose=metadata.gripper_pose.model_dump(), finger_forces=metadata.finger_forces, arm=metadata.arm,
        success=metadata.success, lift_height=metadata.lift_height, placement_section=metadata.placement_section,
        placement_hit=metadata.placement_hit, extra=metadata.extra,
    )
    db.add(grasp)
    db.flush()
    award_bonus(db, grasp, settings)
    log.info("stored grasp %d from robot %d (session %d, %d points, label %r)", grasp.id, robot.id, session.id,
             len(cloud), metadata.raw_label)
    return grasp, True


def check_idempotency_key(key: str | None) -> str | None:
    if key is None:
        return None
    if not (1 <= len(key) <= 100) or not key.isascii() or not key.isprintable():
        raise ServiceError(422, "Idempotency-Key must be 1–100 printable ASCII characters")
    return key
