"""The relational model: accounts, RMS-style studies, robot sessions, grasp records."""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from backend.core.db import Base, UTCDateTime, utcnow


def _enum(cls: type[enum.Enum], name: str) -> Enum:
    # Store values (lowercase strings) and use a CHECK constraint, identical on SQLite and PostgreSQL.
    return Enum(cls, name=name, native_enum=False, values_callable=lambda e: [m.value for m in e], length=32)


class Role(str, enum.Enum):
    participant = "participant"
    researcher = "researcher"
    admin = "admin"


class RobotKind(str, enum.Enum):
    sim = "sim"
    ros = "ros"


class AppointmentStatus(str, enum.Enum):
    booked = "booked"
    active = "active"
    completed = "completed"
    cancelled = "cancelled"
    missed = "missed"


class SessionStatus(str, enum.Enum):
    live = "live"
    ended = "ended"


class QueueStatus(str, enum.Enum):
    waiting = "waiting"
    ready = "ready"  # a slot was made for them; they must begin before offer_expires_at
    started = "started"
    left = "left"
    expired = "expired"


class LogType(str, enum.Enum):
    string = "string"
    numeric = "numeric"
    json = "json"
    score = "score"


class User(Base):
    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    email: Mapped[str | None] = mapped_column(String(320), unique=True)
    display_name: Mapped[str] = mapped_column(String(120), default="")
    password_hash: Mapped[str | None] = mapped_column(String(255))
    role: Mapped[Role] = mapped_column(_enum(Role, "role"), default=Role.participant)
    is_active: Mapped[bool] = mapped_column(Boolean, default=True)
    is_anonymous: Mapped[bool] = mapped_column(Boolean, default=False)
    tutorial_done: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # bytes of clouds a guest has uploaded in all, refused uploads included (CROWDGRASP_GUEST_UPLOAD_MAX_BYTES)
    uploaded_bytes: Mapped[int] = mapped_column(BigInteger, default=0, server_default=text("0"))


class AuthToken(Base):
    """A login session: the cookie and the bearer token are the same opaque secret, stored hashed."""

    __tablename__ = "auth_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)

    user: Mapped[User] = relationship()


class LoginAttempt(Base):
    """Kept in the database so the rate limit holds across server processes."""

    __tablename__ = "login_attempts"
    __table_args__ = (Index("ix_login_attempts_email_at", "email", "at"), Index("ix_login_attempts_ip_at", "ip", "at"))

    id: Mapped[int] = mapped_column(primary_key=True)
    email: Mapped[str] = mapped_column(String(320))
    ip: Mapped[str] = mapped_column(String(64))
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    success: Mapped[bool] = mapped_column(Boolean)


class Robot(Base):
    __tablename__ = "robots"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(120), unique=True)
    kind: Mapped[RobotKind] = mapped_column(_enum(RobotKind, "robot_kind"))
    bridge_url: Mapped[str] = mapped_column(String(500))
    # The rosauth shared secret: needed in clear to compute MACs, never returned after creation.
    secret: Mapped[str] = mapped_column(String(200))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # What the bridge last reported (POST /robot/heartbeat); None until its first heartbeat.
    last_heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    sim_rate_hz: Mapped[float | None] = mapped_column(Float)
    spooled_records: Mapped[int | None] = mapped_column(Integer)
    connected_clients: Mapped[int | None] = mapped_column(Integer)


class Study(Base):
    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    description: Mapped[str] = mapped_column(Text, default="")
    start_date: Mapped[datetime] = mapped_column(UTCDateTime)
    end_date: Mapped[datetime] = mapped_column(UTCDateTime)
    session_minutes: Mapped[int] = mapped_column(Integer, default=10)  # 0 = unlimited
    anonymous_allowed: Mapped[bool] = mapped_column(Boolean, default=False)
    on_the_fly_allowed: Mapped[bool] = mapped_column(Boolean, default=False)
    parallel_allowed: Mapped[bool] = mapped_column(Boolean, default=False)
    repeatable: Mapped[bool] = mapped_column(Boolean, default=False)
    owner_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    conditions: Mapped[list[Condition]] = relationship(back_populates="study", cascade="all, delete-orphan")
    members: Mapped[list[StudyMember]] = relationship(cascade="all, delete-orphan")


class StudyMember(Base):
    """A researcher the study's owner added: members see and change the study and its data as the owner does."""

    __tablename__ = "study_members"

    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), primary_key=True, index=True)
    added_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    user: Mapped[User] = relationship()


class Condition(Base):
    """RMS's unit of assignment: study × interface variant × robot."""

    __tablename__ = "conditions"
    __table_args__ = (UniqueConstraint("study_id", "name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(120))
    interface: Mapped[str] = mapped_column(String(120), default="teleop")
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id", ondelete="RESTRICT"), index=True)

    study: Mapped[Study] = relationship(back_populates="conditions")
    robot: Mapped[Robot] = relationship()


class Slot(Base):
    __tablename__ = "slots"
    __table_args__ = (Index("ix_slots_robot_start", "robot_id", "start"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    condition_id: Mapped[int] = mapped_column(ForeignKey("conditions.id", ondelete="CASCADE"), index=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    # Denormalised from the condition so robot-wide overlap checks are one indexed query.
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id", ondelete="RESTRICT"))
    start: Mapped[datetime] = mapped_column(UTCDateTime)
    end: Mapped[datetime | None] = mapped_column(UTCDateTime)  # None: unlimited on-the-fly session
    on_the_fly: Mapped[bool] = mapped_column(Boolean, default=False)

    condition: Mapped[Condition] = relationship()


class Appointment(Base):
    __tablename__ = "appointments"
    __table_args__ = (Index("ix_appointments_user_status", "user_id", "status"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    slot_id: Mapped[int] = mapped_column(ForeignKey("slots.id", ondelete="CASCADE"), index=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"))
    status: Mapped[AppointmentStatus] = mapped_column(_enum(AppointmentStatus, "appointment_status"))
    # Exactly one live booking per slot: NULL for cancelled rows so they don't collide.
    slot_claim: Mapped[int | None] = mapped_column(Integer, unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    slot: Mapped[Slot] = relationship()


class RobotSession(Base):
    __tablename__ = "sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    appointment_id: Mapped[int] = mapped_column(ForeignKey("appointments.id", ondelete="CASCADE"), unique=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    condition_id: Mapped[int] = mapped_column(ForeignKey("conditions.id", ondelete="CASCADE"))
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id", ondelete="RESTRICT"), index=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    status: Mapped[SessionStatus] = mapped_column(_enum(SessionStatus, "session_status"))
    started_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    ends_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    # A machine-readable cause (time_up, ended_by_participant, ended_by_researcher), then ": " and the
    # researcher's own words when they gave a reason.
    end_reason: Mapped[str | None] = mapped_column(String(300))

    appointment: Mapped[Appointment] = relationship()
    condition: Mapped[Condition] = relationship()
    user: Mapped[User] = relationship()


class SessionLog(Base):
    """RMS's ``logs`` table: what happened in a session, for the study export."""

    __tablename__ = "session_logs"

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    type: Mapped[LogType] = mapped_column(_enum(LogType, "log_type"))
    label: Mapped[str] = mapped_column(String(200))
    entry: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class QueueEntry(Base):
    __tablename__ = "queue_entries"
    __table_args__ = (Index("ix_queue_study_status", "study_id", "status", "id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    status: Mapped[QueueStatus] = mapped_column(_enum(QueueStatus, "queue_status"))
    appointment_id: Mapped[int | None] = mapped_column(ForeignKey("appointments.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    offer_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    note: Mapped[str] = mapped_column(String(300), default="")


class CanonicalObject(Base):
    """A physical object of one study; that study's crowd labels are mapped onto it. Objects with no
    study (``study_id`` NULL) are for records imported without a study: every researcher reads them,
    admins change them (see ``backend.api.access``)."""

    __tablename__ = "objects"
    # NULLs never clash in a unique constraint: names of objects with no study are kept apart in code
    __table_args__ = (UniqueConstraint("study_id", "name", name="uq_objects_study_name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    description: Mapped[str] = mapped_column(Text, default="")
    aliases: Mapped[list[str]] = mapped_column(JSON, default=list)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Grasp(Base):
    __tablename__ = "grasps"
    __table_args__ = (
        UniqueConstraint("robot_id", "idempotency_key"),
        Index("ix_grasps_study_created", "study_id", "created_at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int | None] = mapped_column(ForeignKey("sessions.id", ondelete="SET NULL"), index=True)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"))
    robot_id: Mapped[int | None] = mapped_column(ForeignKey("robots.id", ondelete="SET NULL"))
    source: Mapped[str] = mapped_column(String(20), default="robot")  # robot | import
    idempotency_key: Mapped[str | None] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    captured_at: Mapped[datetime] = mapped_column(UTCDateTime)
    raw_label: Mapped[str | None] = mapped_column(String(200))
    object_id: Mapped[int | None] = mapped_column(ForeignKey("objects.id", ondelete="SET NULL"), index=True)
    cloud_sha256: Mapped[str] = mapped_column(String(64))
    cloud_format: Mapped[str] = mapped_column(String(8))  # pcd | ply, as uploaded
    cloud_points: Mapped[int] = mapped_column(Integer)
    cloud_has_color: Mapped[bool] = mapped_column(Boolean)
    sensor_frame: Mapped[str] = mapped_column(String(120), default="")
    camera_pose: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    gripper_pose: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    finger_forces: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    arm: Mapped[str | None] = mapped_column(String(10))
    success: Mapped[bool] = mapped_column(Boolean, default=True)
    lift_height: Mapped[float | None] = mapped_column(Float)
    placement_section: Mapped[int | None] = mapped_column(Integer)
    placement_hit: Mapped[bool | None] = mapped_column(Boolean)
    # Awarded once, when the grasp's object was among the study's most wanted at labelling time.
    bonus_points: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    extra: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)

    canonical_object: Mapped[CanonicalObject | None] = relationship()


class JobKind(str, enum.Enum):
    model_build = "model_build"
    evaluation = "evaluation"
    merge_training = "merge_training"


class JobStatus(str, enum.Enum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"


class Job(Base):
    """A long-running worker task: its state and progress as users see them."""

    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[JobKind] = mapped_column(_enum(JobKind, "job_kind"))
    status: Mapped[JobStatus] = mapped_column(_enum(JobStatus, "job_status"), default=JobStatus.queued)
    progress: Mapped[float] = mapped_column(Float, default=0.0)  # 0..1
    message: Mapped[str] = mapped_column(Text, default="")
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    celery_id: Mapped[str | None] = mapped_column(String(64))
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


class ObjectModelRow(Base):
    """A merged 3D model of one object, built by a model-build job. Only active models recognise."""

    __tablename__ = "object_models"
    __table_args__ = (Index("ix_object_models_active_label", "active", "label"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), index=True)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"))
    label: Mapped[str] = mapped_column(String(200))
    object_id: Mapped[int | None] = mapped_column(ForeignKey("objects.id", ondelete="SET NULL"))
    blob_sha256: Mapped[str] = mapped_column(String(64))  # the model (.npz) in the blob store
    points: Mapped[int] = mapped_column(Integer)
    views: Mapped[list[dict[str, Any]]] = mapped_column(JSON, default=list)  # grasp id + view→model transform
    grasps: Mapped[list[dict[str, Any]]] = mapped_column(JSON, default=list)  # in the model frame
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class SessionGrant(Base):
    """A rosauth MAC the backend issued for a session (by its ``rand``), so a bridge can ask whether
    the session behind a connected client is still live."""

    __tablename__ = "session_grants"

    rand: Mapped[str] = mapped_column(String(64), primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id", ondelete="CASCADE"))
    issued_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class MergeClassifierRow(Base):
    """A merge classifier retrained from researcher verdicts; its JSON (``MergeClassifier.to_dict``)
    is in the blob store. At most one is active (model builds use it); none active: the shipped one."""

    __tablename__ = "merge_classifiers"
    __table_args__ = (
        # At most one active row, on both databases (a partial unique index).
        Index("uq_merge_classifiers_active", "active", unique=True,
              postgresql_where=text("active"), sqlite_where=text("active")),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    blob_sha256: Mapped[str] = mapped_column(String(64))
    version: Mapped[int] = mapped_column(Integer)  # 1, 2, ...: the n-th classifier trained here
    accept_threshold: Mapped[float] = mapped_column(Float)
    cv: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    n_pairs: Mapped[int] = mapped_column(Integer)  # training rows: the base's pairs plus the verdicts
    n_verdicts: Mapped[int] = mapped_column(Integer)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"))
    active: Mapped[bool] = mapped_column(Boolean, default=False)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), index=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class MergeCandidate(Base):
    """One pairwise merge a model build tested: the views on each side, the registration, the seven
    metrics and the classifier's decision, and a researcher's verdict once judged."""

    __tablename__ = "merge_candidates"
    __table_args__ = (
        Index("ix_merge_candidates_verdict_label", "verdict", "label"),
        Index("ix_merge_candidates_study", "study_id", "id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), index=True)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"))
    label: Mapped[str] = mapped_column(String(200))
    base_view_ids: Mapped[list[str]] = mapped_column(JSON, default=list)
    base_transforms: Mapped[list[list[list[float]]]] = mapped_column(JSON, default=list)  # view -> base node
    target_view_ids: Mapped[list[str]] = mapped_column(JSON, default=list)
    target_transforms: Mapped[list[list[list[float]]]] = mapped_column(JSON, default=list)  # view -> target node
    transformation: Mapped[list[list[float]]] = mapped_column(JSON)  # target node frame -> base node frame
    # "upright" (yaw + translation, both sides knowing up) or "free" (six degrees of freedom); None: not
    # recorded (candidates from before revision 0006). Each kind has its own merge classifier.
    registration: Mapped[str | None] = mapped_column(String(20))
    metrics: Mapped[dict[str, float | None]] = mapped_column(JSON)  # the seven; None where NaN
    p_success: Mapped[float | None] = mapped_column(Float)
    accept_threshold: Mapped[float] = mapped_column(Float)  # of the classifier that decided
    accepted: Mapped[bool] = mapped_column(Boolean)
    fitness: Mapped[float | None] = mapped_column(Float)
    descriptor_gap: Mapped[float | None] = mapped_column(Float)
    classifier_id: Mapped[int | None] = mapped_column(ForeignKey("merge_classifiers.id", ondelete="SET NULL"))
    verdict: Mapped[bool | None] = mapped_column(Boolean)  # True: a good merge; None: not judged yet
    judged_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    judged_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
