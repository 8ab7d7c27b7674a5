"""Request and response bodies of the REST API (pydantic); their docs become the OpenAPI text."""

from __future__ import annotations

from datetime import date, datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, EmailStr, Field, field_validator

from backend.models import AppointmentStatus, LogType, QueueStatus, RobotKind, Role, SessionStatus


def _no_nul(value: str) -> str:
    if "\x00" in value:
        raise ValueError("must not contain NUL characters")
    return value


def _aware(value: datetime) -> datetime:
    if value.tzinfo is None:
        raise ValueError("must include a timezone, e.g. 2026-01-31T14:00:00Z")
    return value


Text = Annotated[str, AfterValidator(_no_nul)]
Name = Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_no_nul)]
AwareDatetime = Annotated[datetime, AfterValidator(_aware)]
DbInt = Annotated[int, Field(ge=1, le=2_147_483_647)]


class ORMModel(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# --- accounts -------------------------------------------------------------------------------

class RegisterIn(BaseModel):
    email: EmailStr = Field(max_length=320)
    password: Annotated[str, Field(min_length=8, max_length=256), AfterValidator(_no_nul)]
    display_name: Annotated[str, Field(max_length=120), AfterValidator(_no_nul)] = ""


class LoginIn(BaseModel):
    email: Annotated[str, Field(min_length=1, max_length=320), AfterValidator(_no_nul)]
    password: Annotated[str, Field(min_length=1, max_length=256), AfterValidator(_no_nul)]


class UserOut(ORMModel):
    id: int
    email: str | None
    display_name: str
    role: Role
    is_active: bool
    is_anonymous: bool
    tutorial_done: bool
    created_at: datetime


class LoginOut(BaseModel):
    access_token: str = Field(description="Send as `Authorization: Bearer <token>`; the same value is set as an HttpOnly cookie.")
    token_type: Literal["bearer"] = "bearer"
    expires_at: datetime
    user: UserOut


class UserPage(BaseModel):
    items: list[UserOut]
    total: int = Field(description="Every account matching the filters, whatever `limit` says.")
    limit: int
    offset: int


class UserUpdate(BaseModel):
    """Admins change roles and activation; users change their own display name and tutorial flag."""

    display_name: Annotated[str, Field(max_length=120), AfterValidator(_no_nul)] | None = None
    role: Role | None = None
    is_active: bool | None = None
    tutorial_done: bool | None = None


class Message(BaseModel):
    detail: str


# --- robots -----------------------------------------------------------------------------------

class RobotIn(BaseModel):
    name: Name
    kind: RobotKind
    bridge_url: Annotated[str, Field(min_length=1, max_length=500, pattern=r"^wss?://\S+$"), AfterValidator(_no_nul)]
    description: Annotated[str, Field(max_length=2000), AfterValidator(_no_nul)] = ""
    secret: Annotated[str, Field(min_length=16, max_length=200), AfterValidator(_no_nul)] | None = Field(
        None, description="rosauth shared secret; generated when omitted. A real rosauth node needs exactly 16 characters.")


class RobotUpdate(BaseModel):
    name: Name | None = None
    bridge_url: Annotated[str, Field(min_length=1, max_length=500, pattern=r"^wss?://\S+$"), AfterValidator(_no_nul)] | None = None
    description: Annotated[str, Field(max_length=2000), AfterValidator(_no_nul)] | None = None


class RobotOut(ORMModel):
    id: int
    name: str
    kind: RobotKind
    bridge_url: str
    description: str
    created_at: datetime


class HeartbeatIn(BaseModel):
    """What a bridge reports every few seconds (robot token)."""

    model_config = ConfigDict(extra="forbid")

    sim_rate_hz: float | None = Field(None, ge=0, le=100_000, description="Simulation steps per second; null for a real robot.")
    spooled_records: int = Field(0, ge=0, le=10_000_000, description="Grasp records waiting in the bridge's spool to be posted.")
    connected_clients: int = Field(0, ge=0, le=100_000, description="Browser clients connected to the bridge now.")


class GrantWatchIn(BaseModel):
    """A bridge's long-poll (robot token): the MACs of its connected clients, by their ``rand``."""

    model_config = ConfigDict(extra="forbid")

    rands: list[Annotated[str, Field(min_length=1, max_length=256)]] = Field(
        ..., max_length=1000, description="The `rand` of each connected client's MAC.")
    wait_s: float = Field(10.0, ge=0, le=30, description="How long to wait for one of them to end before answering "
                                                         "that all are live.")


class GrantStateOut(BaseModel):
    rand: str
    status: Literal["live", "ended", "unknown"] = Field(
        description="`unknown`: this backend never issued the MAC for this robot, or its session was deleted.")
    session_id: int | None = None
    end_reason: str | None = None


class GrantWatchOut(BaseModel):
    """Each asked-about MAC's state, sent as soon as one is not live (or after `wait_s`, all live)."""

    grants: list[GrantStateOut]


class RobotHealthOut(BaseModel):
    robot_id: int
    name: str
    kind: RobotKind
    bridge_url: str
    reachable: bool = Field(description="Whether the backend could open a TCP connection to the bridge URL just now.")
    reachable_detail: str = Field("", description="Why not, when it could not.")
    checked_at: datetime
    sim_rate_hz: float | None
    spooled_records: int | None
    connected_clients: int | None
    last_heartbeat_at: datetime | None
    heartbeat_age_seconds: float | None = Field(description="Seconds since the last heartbeat; null: never.")
    last_grasp_at: datetime | None = Field(description="When the newest grasp record from this robot was captured.")


class RobotCredentials(RobotOut):
    """Returned once, at creation or rotation: configure the bridge with these."""

    secret: str
    token: str


# --- studies ----------------------------------------------------------------------------------

class StudyBase(BaseModel):
    name: Name
    description: Annotated[str, Field(max_length=10_000), AfterValidator(_no_nul)] = ""
    start_date: AwareDatetime
    end_date: AwareDatetime
    session_minutes: int = Field(10, ge=0, le=24 * 60, description="Length of every session; 0 means unlimited.")
    anonymous_allowed: bool = False
    on_the_fly_allowed: bool = False
    parallel_allowed: bool = False
    repeatable: bool = False


class StudyIn(StudyBase):
    pass


class StudyUpdate(BaseModel):
    name: Name | None = None
    description: Annotated[str, Field(max_length=10_000), AfterValidator(_no_nul)] | None = None
    start_date: AwareDatetime | None = None
    end_date: AwareDatetime | None = None
    session_minutes: int | None = Field(None, ge=0, le=24 * 60)
    anonymous_allowed: bool | None = None
    on_the_fly_allowed: bool | None = None
    parallel_allowed: bool | None = None
    repeatable: bool | None = None


class ConditionIn(BaseModel):
    name: Name
    interface: Annotated[str, Field(min_length=1, max_length=120), AfterValidator(_no_nul)] = "teleop"
    robot_id: DbInt


class ConditionOut(ORMModel):
    id: int
    study_id: int
    name: str
    interface: str
    robot_id: int


class PointsOut(BaseModel):
    """What each achievement is worth, so the page can say so before it happens."""

    grasp: int
    placement_hit: int
    wanted_bonus: int


class StudyOut(ORMModel, StudyBase):
    id: int
    owner_id: int | None
    created_at: datetime
    conditions: list[ConditionOut]
    points: PointsOut | None = None
    can_edit: bool = Field(False, description="Whether the caller may change the study and see its data (owner, member, admin).")
    can_manage_members: bool = Field(False, description="Whether the caller may add or remove members (owner, admin).")


class MemberIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    email: Annotated[str, Field(min_length=3, max_length=320), AfterValidator(_no_nul)]


class MemberOut(BaseModel):
    study_id: int
    user_id: int
    email: str | None
    display_name: str
    role: Role
    owner: bool = Field(description="True for the study's owner (listed first; not removable).")
    added_at: datetime | None


class SlotSeries(BaseModel):
    first_start: AwareDatetime
    count: int = Field(ge=1, le=500)
    gap_minutes: int = Field(0, ge=0, le=7 * 24 * 60, description="Minutes between one slot's end and the next one's start.")


HHMM = Annotated[str, Field(pattern=r"^([01][0-9]|2[0-3]):[0-5][0-9]$", description="Local wall-clock time, HH:MM.")]


class SlotPattern(BaseModel):
    """Slots on chosen weekdays between two local times, back to back (`gap_minutes` apart), on every
    day from `from_date` to `to_date` (both included), in the given IANA time zone."""

    model_config = ConfigDict(extra="forbid")

    from_date: date
    to_date: date
    weekdays: list[Annotated[int, Field(ge=0, le=6)]] = Field(min_length=1, max_length=7, description="0 = Monday … 6 = Sunday.")
    day_start: HHMM = "09:00"
    day_end: HHMM = "17:00"
    timezone: Annotated[str, Field(min_length=1, max_length=64)] = Field("UTC", description="IANA name, e.g. Europe/Berlin (the browser's).")
    gap_minutes: int = Field(0, ge=0, le=24 * 60, description="Minutes between one slot's end and the next one's start.")


class SlotsIn(BaseModel):
    """Exactly one of explicit `starts`, a `series` or a weekly `pattern`; each slot lasts the study's session length."""

    condition_id: DbInt
    starts: list[AwareDatetime] | None = Field(None, max_length=500)
    series: SlotSeries | None = None
    pattern: SlotPattern | None = None


class SlotPreview(BaseModel):
    """A would-be slot of a `dry_run`, and why it would be refused."""

    start: datetime
    end: datetime
    condition_id: int
    robot_id: int
    conflict: str | None = Field(description="null, or a sentence: an overlap (with which slot on which robot), "
                                             "outside the study's dates, in the past.")


class BookingOut(BaseModel):
    appointment_id: int
    user_id: int
    display_name: str
    email: str | None
    status: AppointmentStatus


class SlotOut(ORMModel):
    id: int
    study_id: int
    condition_id: int
    robot_id: int
    start: datetime
    end: datetime | None
    on_the_fly: bool
    booked: bool = False
    bookings: list[BookingOut] | None = Field(None, description="Staff of the study only: every appointment on the slot, "
                                                                 "cancelled ones included; null for participants.")


# --- booking, queue, sessions -----------------------------------------------------------------

class AppointmentOut(ORMModel):
    id: int
    slot_id: int
    study_id: int
    user_id: int
    status: AppointmentStatus
    created_at: datetime
    slot: SlotOut


class QueueOut(BaseModel):
    study_id: int
    status: QueueStatus
    position: int | None = Field(None, description="1 = next in line; null once a slot is ready.")
    estimated_wait_seconds: float | None = None
    appointment: AppointmentOut | None = Field(None, description="Set when status is `ready`: begin it now.")
    offer_expires_at: datetime | None = None
    note: str = ""


class MacOut(BaseModel):
    mac: str
    client: str
    dest: str
    rand: str
    t: int
    level: str
    end: int


class SessionStartOut(BaseModel):
    session_id: int
    robot_url: str
    robot_id: int
    interface: str
    auth: MacOut = Field(description="Send as a rosbridge `auth` op before anything else.")
    ends_at: datetime | None


class LogIn(BaseModel):
    type: LogType
    label: Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_no_nul)]
    entry: Any = Field(description="string, number or JSON value, per `type`; `score` takes a number")


class LogOut(ORMModel):
    id: int
    session_id: int
    type: LogType
    label: str
    entry: str
    created_at: datetime


class GraspSummary(ORMModel):
    id: int
    raw_label: str | None
    object_id: int | None
    success: bool
    placement_section: int | None
    placement_hit: bool | None
    bonus_points: int
    captured_at: datetime


class SessionOut(ORMModel):
    id: int
    appointment_id: int
    study_id: int
    condition_id: int
    robot_id: int
    user_id: int
    status: SessionStatus
    started_at: datetime
    ends_at: datetime | None
    ended_at: datetime | None
    end_reason: str | None
    score: float = 0
    grasps: list[GraspSummary] = []
    grasp_count: int = 0
    participant: str | None = Field(None, description="The participant's display name (email when they set none).")
    condition: str | None = Field(None, description="The condition's name.")
    robot: str | None = Field(None, description="The robot's name.")
    seconds_left: float | None = Field(None, description="Until ends_at, for a live session; null when unlimited or ended.")


class SessionEndIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    reason: Annotated[str, Field(max_length=250), AfterValidator(_no_nul)] | None = Field(
        None, description="Why the session was ended; stored after the cause in `end_reason`.")


class WatchOut(BaseModel):
    session_id: int
    robot_url: str
    robot_id: int
    ends_at: datetime | None
    auth: MacOut = Field(description="Send as the rosbridge `auth` op; `level` is `watch`: the bridge refuses control.")


# --- grasps -----------------------------------------------------------------------------------

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Quat = Annotated[list[float], Field(min_length=4, max_length=4)]


class Pose(BaseModel):
    frame: Annotated[str, Field(max_length=120), AfterValidator(_no_nul)] = "base_link"
    position: Vec3
    orientation: Quat = Field(description="quaternion x, y, z, w")

    @field_validator("position", "orientation")
    @classmethod
    def _finite(cls, values: list[float]) -> list[float]:
        if any(v != v or v in (float("inf"), float("-inf")) for v in values):
            raise ValueError("must be finite numbers")
        return values


ForceSeries = Annotated[list[Annotated[list[float], Field(min_length=2, max_length=2)]], Field(max_length=10_000)]


class GraspMetadata(BaseModel):
    """The `metadata` part of a grasp upload (DESIGN.md's grasp record)."""

    model_config = ConfigDict(extra="forbid")

    captured_at: AwareDatetime
    raw_label: Annotated[str, Field(max_length=200), AfterValidator(_no_nul)] | None = None
    sensor_frame: Annotated[str, Field(max_length=120), AfterValidator(_no_nul)] = ""
    camera_pose: Pose | None = None
    gripper_pose: Pose
    finger_forces: dict[Annotated[str, Field(max_length=40)], ForceSeries] = Field(default_factory=dict)
    success: bool = True
    lift_height: float | None = Field(None, ge=-10, le=10)
    placement_section: int | None = Field(None, ge=0, le=100)
    placement_hit: bool | None = None
    arm: Literal["left", "right"] | None = None
    session_id: DbInt | None = Field(None, description="Optional; the backend checks it against the robot's session at captured_at.")
    extra: dict[str, Any] = Field(default_factory=dict)


class GraspOut(ORMModel):
    id: int
    session_id: int | None
    study_id: int | None
    robot_id: int | None
    source: str
    created_at: datetime
    captured_at: datetime
    raw_label: str | None
    object_id: int | None
    cloud_sha256: str
    cloud_format: str
    cloud_points: int
    cloud_has_color: bool
    sensor_frame: str
    camera_pose: dict[str, Any] | None
    gripper_pose: dict[str, Any] | None
    finger_forces: dict[str, Any] | None
    arm: str | None
    success: bool
    lift_height: float | None
    placement_section: int | None
    placement_hit: bool | None
    bonus_points: int


class GraspUpdate(BaseModel):
    """Participants set `raw_label` during their session; robots set placement; researchers anything here."""

    model_config = ConfigDict(extra="forbid")

    raw_label: Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_no_nul)] | None = None
    object_id: DbInt | None = None
    placement_section: int | None = Field(None, ge=0, le=100)
    placement_hit: bool | None = None
    success: bool | None = None


class GraspPage(BaseModel):
    items: list[GraspOut]
    total: int
    limit: int
    offset: int


class ObjectIn(BaseModel):
    name: Name
    description: Annotated[str, Field(max_length=2000), AfterValidator(_no_nul)] = ""
    aliases: list[Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_no_nul)]] = Field(default_factory=list, max_length=200)


class ObjectCreate(ObjectIn):
    study_id: int | None = Field(None, ge=1, le=2_147_483_647, description=(
        "The study the object belongs to: its staff manage it, and only its records map onto it. "
        "Researchers must give one of their studies; an admin may leave it out for records imported "
        "without a study."))


class ObjectOut(ORMModel):
    id: int
    study_id: int | None = Field(description="The study it belongs to; null: the records imported without a study.")
    name: str
    description: str
    aliases: list[str]
    created_at: datetime


class LabelSuggestion(BaseModel):
    object_id: int | None = Field(description="The canonical object to map onto; null: another label with no object yet.")
    name: str = Field(description="The object's name, or the other label.")
    reason: Literal["spelling", "clouds"] = Field(
        description="`spelling`: case, plural, punctuation or a typo; `clouds`: its records merged into one model with the other's.")
    detail: str = Field(description="The evidence, in words.")


class LabelGroupOut(BaseModel):
    raw_label: str = Field(description="A crowd label exactly as written (trimmed).")
    records: int
    object_id: int | None = Field(description="The object most of its records are mapped to, if any.")
    object_name: str | None
    suggestions: list[LabelSuggestion]


class LabelAssignIn(BaseModel):
    """Map every record of these labels onto one object: an existing `object_id`, or a `new_object_name`."""

    model_config = ConfigDict(extra="forbid")

    raw_labels: list[Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_no_nul)]] = Field(
        min_length=1, max_length=500)
    object_id: DbInt | None = None
    new_object_name: Name | None = None


class LabelAssignOut(BaseModel):
    updated: int = Field(description="Records now mapped onto the object.")
    object: ObjectOut = Field(description="The object, with the labels added to its aliases.")


class LabelCount(BaseModel):
    raw_label: str
    count: int


class ObjectAgreementOut(BaseModel):
    object_id: int
    name: str
    records: int = Field(description="The study's records mapped onto the object.")
    labels: list[LabelCount] = Field(description="The labels those records carry, most used first.")
    agreement: float | None = Field(description="Share of its labelled records whose normalised label (case, "
                                                "punctuation and plurals aside) is the most common one; null: none labelled.")


class WantedOut(BaseModel):
    object_id: int
    name: str
    views: int = Field(description="Successful pickups of this object in the study so far.")
    bonus_points: int


# --- perception jobs, models, recognition -------------------------------------------------------

class JobOut(ORMModel):
    id: int
    kind: str
    status: str = Field(description="queued, running, succeeded or failed")
    progress: float = Field(description="0 to 1")
    message: str
    params: dict[str, Any]
    result: dict[str, Any] | None
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class ModelBuildIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    study_id: DbInt | None = Field(None, description="Build from this study's grasps; omit for every grasp (the global models).")
    object_ids: list[DbInt] | None = Field(None, max_length=1000, description="Only these canonical objects.")
    mode: Literal["incremental", "full"] = Field(
        "incremental", description="`incremental`: new views merge into the active models (Algorithm 1); `full`: rebuild.")


class GraspStats(BaseModel):
    grasps: int = Field(description="Distinct grasps mapped onto the model.")
    attempts: int
    successes: int
    success_rate: float | None = Field(description="successes / attempts over every grasp; null without attempts.")
    best_index: int | None = Field(description="Index in `grasps` of the best success rate (ties: more attempts).")


class GraspOutcomeIn(BaseModel):
    """An executed grasp's outcome, fed back into the model's grasp statistics (the ranking learns)."""

    grasp_id: str = Field(min_length=1, max_length=100, description="The grasp's `grasp_id` in the model (a recognition returns it).")
    success: bool = Field(description="Whether the object was lifted and held.")


class ModelOut(ORMModel):
    id: int
    job_id: int | None
    study_id: int | None
    label: str
    object_id: int | None
    points: int
    active: bool
    created_at: datetime
    views: list[dict[str, Any]] = Field(description="Source views: `view_id` (the grasp id) and the view→model transform.")
    grasps: list[dict[str, Any]] = Field(description="Grasps in the model frame, with attempts and successes.")
    grasp_stats: GraspStats | None = None


class EvaluationIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    study_id: DbInt = Field(description="Evaluate this study's labelled records of successful pickups.")
    iterations: int = Field(5, ge=1, le=50, description="Random train/test splits, each evaluated afresh.")
    train_fraction: float = Field(0.5, gt=0, lt=1, description="Share of each object's records that trains; every "
                                  "object keeps at least one record each side, so it needs at least 2.")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="Seed of the random splits (the same seed, the same splits).")


class PregraspOut(BaseModel):
    position: list[float] = Field(description="The pre-grasp's tool frame position (metres, query frame).")
    quaternion_xyzw: list[float] = Field(description="Its orientation, (x, y, z, w): the grasp's own.")
    pose: list[list[float]] = Field(description="The same as a 4×4 matrix.")


class RestPoseOut(BaseModel):
    model_id: int | str = Field(description="The model (one rest pose of the object) whose crowd grasp this is.")
    registration_tilt_deg: float = Field(description="Degrees between the model's up and the query's, as registered.")
    as_query: bool = Field(description="Whether the model shows the object in the query's rest pose (after standing it up).")
    stood_up: bool = Field(description="A lying bar the registration rolled over, stood back upright.")


class PlannedGraspOut(BaseModel):
    """One grasp ready to execute in the query cloud's frame (the tool frame: x the approach axis,
    y the closing direction, z along the pads)."""

    model_config = ConfigDict(extra="allow")

    grasp_id: str | None = Field(None, description="The grasp's id in its model: report its outcome with it "
                                                   "(`POST /models/{model_id}/grasp-outcomes`).")
    model_id: int | str | None = Field(None, description="The model whose grasp statistics it belongs to.")
    source_view: str | None = Field(None, description="The grasp record it came from.")
    position: list[float] = Field(description="The tool frame's position at the grasp (metres, query frame).")
    quaternion_xyzw: list[float] = Field(description="The tool frame's orientation, (x, y, z, w).")
    pose: list[list[float]] = Field(description="The grasp as a 4×4 matrix (query frame).")
    pregrasp: PregraspOut | None = Field(None, description="Where the approach starts: 10 cm back along the approach axis.")
    approach: list[float] | None = Field(None, description="Unit vector the gripper moves along from the pre-grasp to the grasp.")
    closing: list[float] | None = Field(None, description="Unit vector the fingers close along.")
    opening_m: float | None = Field(None, description="Open the gripper this wide before the approach (metres).")
    rest_pose: RestPoseOut | None = Field(None, description="The rest pose the grasp was recorded in.")
    corrections: list[str] = Field([], description="What planning did to the registered pose, in order.")
    attempts: int = Field(description="Executions recorded for this grasp (the crowd's pick counts as one).")
    successes: int = Field(description="Of them, lifted and held.")
    success_rate: float = Field(description="successes / attempts (0 without attempts).")


class PlannedGraspDebug(BaseModel):
    grasp_id: str | None
    model_id: int | str
    kept: bool = Field(description="Whether it is in `grasps`.")
    why: str = Field(description='"kept", or why it was dropped.')
    corrections: list[str]
    rest_pose: RestPoseOut


class GraspPlanningOut(BaseModel):
    """How the answer's grasps were planned: every registered grasp, kept or dropped, and why."""

    planned: bool = Field(description="false with `plan=false`: the grasps are the registration's, uncorrected.")
    support_plane: dict[str, Any] | None = Field(None, description="`normal` (unit, pointing up) and `offset` "
                                                                   "(normal·p + offset = 0) in the query's frame; null: none known.")
    up: str | None = Field(None, description="Which way planning took as up: the support plane's normal, or without one "
                                             "the cloud's +z (a robot's base frame, as grasp records are).")
    skipped_corrections: list[str] = Field([], description="Corrections not applied for want of a support plane (or with plan=false).")
    grasps: list[PlannedGraspDebug] = Field([], description="Every grasp considered, in ranking order.")
    ms: float | None = Field(None, description="Worker time spent planning, in milliseconds.")


class RecognitionOut(BaseModel):
    model_config = ConfigDict(extra="allow")

    label: str | None = Field(None, description='The object, or "unknown" when the cloud resembles no model '
                                                '(with `open_set`, the default).')
    reason: str | None = Field(None, description='Why the answer is "unknown", when it is.')
    object_id: int | None = None
    model_id: int | None = None
    score: float | None = None
    candidates: list[dict[str, Any]] = []
    grasps: list[PlannedGraspOut] = Field([], description=(
        "The recognised object's grasps ready to execute in the query cloud's frame, best first: corrected against "
        "the query's points and the support plane, each with its pre-grasp, approach, opening, rest pose and "
        "statistics. Execute the first the arm reaches."))
    grasp_planning: GraspPlanningOut | None = Field(None, description="Why each grasp was kept or dropped (debug).")
    model_to_query: list[list[float]] | None = None
    objects: list[dict[str, Any]] | None = Field(None, description="With `segment=true`: one answer per object in the scene "
                                                                   "(each with its own `grasps` and `grasp_planning`).")
    ms: float = Field(description="Worker time for this recognition, in milliseconds.")


# --- merges: candidate pairwise merges and the merge classifier ----------------------------------

class MergeCandidateOut(ORMModel):
    id: int
    job_id: int | None = Field(description="The model build that tested this pair.")
    study_id: int | None
    label: str = Field(description="The object both sides were labelled as.")
    base_view_ids: list[str] = Field(description="Grasp ids of the views in the base node.")
    base_transforms: list[list[list[float]]] = Field(description="Per base view: 4×4, view cloud (robot base frame) → base node frame.")
    target_view_ids: list[str] = Field(description="Grasp ids of the views in the target node.")
    target_transforms: list[list[list[float]]] = Field(description="Per target view: 4×4, view cloud → target node frame.")
    transformation: list[list[float]] = Field(description="The registration, 4×4: target node frame → base node frame.")
    registration: str | None = Field(description="`upright` (turn about the vertical and translation: both sides knew "
                                                  "which way is up) or `free` (six degrees of freedom); null: recorded "
                                                  "before the kind was stored.")
    metrics: dict[str, float | None] = Field(description="The seven merge metrics (paper eqs. 1–7); null where undefined (no colour).")
    p_success: float | None = Field(description="The classifier's P(successful merge).")
    accept_threshold: float = Field(description="The deciding classifier's threshold on p_success.")
    accepted: bool = Field(description="Whether the classifier accepted the merge.")
    fitness: float | None
    descriptor_gap: float | None
    classifier_id: int | None = Field(description="The merge classifier that decided; null: the shipped one.")
    verdict: bool | None = Field(description="A researcher's verdict: true = a good merge, false = reject, null = pending.")
    judged_by: int | None
    judged_at: datetime | None
    created_at: datetime


class MergeCandidatePage(BaseModel):
    items: list[MergeCandidateOut]
    total: int
    limit: int
    offset: int


class VerdictIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    merge: bool = Field(description="true: the two sides are the same object and registered correctly; false: reject.")


class MergeTrainingIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    study_id: DbInt | None = Field(None, description="Use this study's verdicts; omit for every verdict.")
    max_fpr: float = Field(0.03, ge=0, le=1, description="Bound on the cross-validated false-positive rate.")
    activate: bool = Field(True, description="Activate the new classifier if its cross-validated FPR is within max_fpr.")


class MergeClassifierOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int | None = Field(description="null for the shipped classifier.")
    source: Literal["trained", "shipped"] = Field(
        description="`trained`: retrained here from researcher verdicts; "
                    "`shipped`: worker/merge_classifier.json, the tree for upright registrations (every grasp record's).")
    version: int | None
    active: bool = Field(description="Whether model builds use this classifier now.")
    accept_threshold: float
    cv: dict[str, Any] = Field(description="Cross-validated figures: accuracy, fpr, tpr, folds, n, max_fpr, ...")
    params: dict[str, Any] = Field(description="The selected tree settings.")
    n_pairs: int = Field(description="Training pairs: the base classifier's plus the verdicts.")
    n_verdicts: int = Field(description="Of them, researcher verdicts.")
    study_id: int | None = None
    job_id: int | None = None
    created_by: int | None = None
    created_at: datetime | None = None


class MergeClassifierDetail(MergeClassifierOut):
    tree: str = Field(description="The decision tree as indented text rules.")
    rules: list[str] = Field(description="One rule per leaf: `if <conditions> then merge|reject (p=…)`.")
    depth: int
    provenance: dict[str, Any] = Field(description="Where the training pairs came from (long lists left out).")


class MergeClassifierList(BaseModel):
    active_id: int | None = Field(description="The active trained classifier; null: the shipped one is in use.")
    default: MergeClassifierOut = Field(description="The shipped classifier (active when no trained one is).")
    items: list[MergeClassifierOut] = Field(description="The trained classifiers, newest first.")


# --- study report -----------------------------------------------------------------------------

class ReportSessions(BaseModel):
    total: int
    completed: int = Field(description="Ran their full time (ended at their end time), or had no time limit and "
                                       "their participant ended them.")
    ended_early: int = Field(description="Ended before their time by the participant or a researcher.")
    running: int = Field(description="Live now, inside their time.")
    hours: float = Field(description="Session hours, each from its start to its end (a running one: to now).")


class ReportGrasps(BaseModel):
    total: int = Field(description="The study's grasp records (imported ones included).")
    in_sessions: int = Field(description="Of them, records made in the study's sessions.")
    successes: int
    per_hour: float | None = Field(description="Records made in sessions per session hour; null: no session time yet.")
    success_rate: float | None = Field(description="Share of the records whose pickup succeeded; null: no records.")
    placement_attempts: int = Field(description="Records whose placement was detected (hit or miss).")
    placement_hits: int = Field(description="Of them, placed in the highlighted section.")
    placement_hit_rate: float | None


class ReportLabels(BaseModel):
    labelled_records: int = Field(description="Records with a non-blank label.")
    unlabelled_records: int
    distinct_raw_labels: int = Field(description="Distinct label texts, exactly as typed (surrounding spaces aside).")
    objects: int = Field(description="Canonical objects the study's records are mapped onto.")
    records_on_objects: int = Field(description="Records mapped onto a canonical object.")
    labelled_records_on_objects: int = Field(description="Of them, labelled ones: what both agreement figures are over.")
    agreement_before: float | None = Field(
        description="Before curation (raw text): over the labelled records mapped onto an object, the share whose "
                    "text, exactly as typed, is the most common text among their object's records. Null: no "
                    "labelled record is on an object yet.")
    agreement_after: float | None = Field(
        description="After curation (curated objects): over the same records, the share whose label as curation "
                    "reads it (case, punctuation and plurals aside) is their object's most common one; the "
                    "record-weighted mean of `objects[].agreement`.")


class ReportObject(BaseModel):
    object_id: int
    name: str
    records: int = Field(description="The study's records mapped onto the object.")
    labelled_records: int
    distinct_labels: int = Field(description="Distinct label texts among its records.")
    top_label: str | None = Field(description="The text its records carry most.")
    models: int = Field(description="The study's active models of the object.")
    agreement_before: float | None = Field(description="Share of its labelled records carrying `top_label` exactly.")
    agreement: float | None = Field(description="Share of its labelled records whose normalised label is the most "
                                                "common one (as `GET /studies/{id}/objects/agreement`).")


class ReportConfusion(BaseModel):
    labels: list[str] = Field(description="The actual objects (rows).")
    predicted: list[str] = Field(description="What they were recognised as (columns): the labels, and `unknown` "
                                             "when a test view was answered so.")
    matrix: list[list[int]]


class ReportLeftOut(BaseModel):
    object: str = Field(description="The object (its canonical name, or the crowd label when unmapped).")
    records: int = Field(description="Its usable labelled records of successful pickups.")
    needed: int = Field(description="How many it needs: one to train on, one to test.")
    reason: str = Field(description="The same in words, e.g. `mug has 1 record, needs at least 2`.")


class ReportEvaluation(BaseModel):
    job_id: int
    finished_at: datetime | None
    accuracy_mean: float | None = Field(description="Mean recognition accuracy over the iterations; null when the "
                                                    "evaluation recognised no test view (see `no_accuracy_reason`).")
    accuracy_std: float | None = Field(description="Its standard deviation over the iterations; null with it.")
    no_accuracy_reason: str | None = Field(
        None, description="Why there is no accuracy: the evaluation was refused (no object had a training and a "
                          "test record) or recognised no test view; null when there is one.")
    test_views: int | None = Field(None, description="Test views recognised over all iterations; null: not recorded.")
    left_out: list[ReportLeftOut] = Field([], description="Objects left out for too few records, with why.")
    iterations: int
    models_per_object: float | None = Field(description="The evaluation's own models per object (its training builds).")
    confusion: ReportConfusion


class StudyReportOut(BaseModel):
    study_id: int
    study_name: str
    generated_at: datetime
    participants: int = Field(description="Distinct users with at least one session in the study.")
    sessions: ReportSessions
    grasps: ReportGrasps
    labels: ReportLabels
    objects: list[ReportObject] = Field(description="Per canonical object with records in the study, most records first.")
    models: int = Field(description="The study's active models.")
    models_per_object: float | None = Field(description="Active models per modelled object (per distinct model label); "
                                                        "null: none built.")
    evaluation: ReportEvaluation | None = Field(
        description="The study's latest succeeded evaluation, else its latest refused one (accuracy null, with why); "
                    "null: none yet.")
