"""RMS-style scheduling: slots, bookings, on-the-fly sessions and the live queue.

The rules (each has a test in tests/backend/test_scheduling.py):
- a slot lasts the study's session length (end = start + length) and lies inside the study's dates;
- slots on one robot never overlap; in a non-parallel study no two slots of the study overlap;
- a participant holds at most one open booking per study, and none again in a non-repeatable study
  once they have taken part;
- a slot holds one booking; past or started slots cannot be booked;
- an on-the-fly session goes to the condition with the fewest slots (ties at random), and is not
  started while a session runs (in the study, when it is not parallel; on the robot, always) or when the
  robot's next booked slot starts before this session would end; the participant waits in the queue
  and is offered the robot as soon as these allow.
"""

from __future__ import annotations

import logging
import random
from dataclasses import dataclass
from datetime import UTC, date, datetime, time, timedelta
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from sqlalchemy import func, or_, select, update
from sqlalchemy.orm import Session

from backend.core.config import Settings
from backend.core.db import utcnow
from backend.models import (
    Appointment,
    AppointmentStatus,
    Condition,
    QueueEntry,
    QueueStatus,
    RobotSession,
    SessionStatus,
    Slot,
    Study,
    User,
)
from backend.services.errors import ServiceError, conflict, forbidden

log = logging.getLogger(__name__)

OPEN_APPOINTMENT = (AppointmentStatus.booked, AppointmentStatus.active)
TOOK_PART = (AppointmentStatus.booked, AppointmentStatus.active, AppointmentStatus.completed)



def session_length(study: Study) -> timedelta | None:
    return timedelta(minutes=study.session_minutes) if study.session_minutes > 0 else None


def _overlapping_slots(db: Session, start: datetime, end: datetime | None, *, robot_id: int | None = None,
                       study_id: int | None = None, booked_only: bool = False) -> list[Slot]:
    query = select(Slot).where(or_(Slot.end.is_(None), Slot.end > start))
    if end is not None:
        query = query.where(Slot.start < end)
    if robot_id is not None:
        query = query.where(Slot.robot_id == robot_id)
    if study_id is not None:
        query = query.where(Slot.study_id == study_id)
    if booked_only:
        query = query.join(Appointment, Appointment.slot_claim == Slot.id)
    return list(db.scalars(query))


@dataclass(frozen=True)
class PlannedSlot:
    """A would-be slot and why it would be refused (None: it would be created)."""

    start: datetime
    end: datetime
    conflict: str | None = None
    # "invalid" (past, outside the dates: 422) or "overlap" (409), when there is a conflict.
    kind: str | None = None


def _fmt(moment: datetime) -> str:
    return moment.isoformat()


def plan_slots(db: Session, study: Study, condition: Condition, starts: list[datetime]) -> list[PlannedSlot]:
    """Every requested slot with its conflict, if any: in the past, outside the study's dates, overlapping
    another requested slot, a slot on the robot (any study) or, in a non-parallel study, one of the study's."""
    length = session_length(study)
    if length is None:
        raise ServiceError(422, "this study has unlimited session length: it runs on-the-fly sessions only, not slots")
    if not starts:
        raise ServiceError(422, "no slot starts given: send `starts`, a `series` or a `pattern`")
    now = utcnow()
    wanted = sorted(starts)
    first, last_end = wanted[0], wanted[-1] + length
    # One query per scope for the whole request, then the checks in memory.
    on_robot = _overlapping_slots(db, first, last_end, robot_id=condition.robot_id)
    in_study = [] if study.parallel_allowed else _overlapping_slots(db, first, last_end, study_id=study.id)
    planned: list[PlannedSlot] = []
    previous: datetime | None = None
    for start in wanted:
        end = start + length
        conflict, kind = None, None
        if start < now:
            conflict, kind = f"slot start {_fmt(start)} is in the past", "invalid"
        elif start < study.start_date or end > study.end_date:
            conflict, kind = (f"slot {_fmt(start)}–{_fmt(end)} lies outside the study's dates "
                              f"({_fmt(study.start_date)} to {_fmt(study.end_date)})"), "invalid"
        elif previous is not None and start < previous + length:
            conflict, kind = f"the requested slots at {_fmt(previous)} and {_fmt(start)} overlap", "overlap"
        else:
            clash = next((s for s in on_robot if s.start < end and (s.end is None or s.end > start)), None)
            if clash is not None:
                conflict, kind = (f"slot at {_fmt(start)} overlaps slot {clash.id} on robot {condition.robot_id}",
                                  "overlap")
            else:
                clash = next((s for s in in_study if s.start < end and (s.end is None or s.end > start)), None)
                if clash is not None:
                    conflict, kind = (f"slot at {_fmt(start)} overlaps slot {clash.id} (robot {clash.robot_id}); "
                                      "the study is not parallel"), "overlap"
        planned.append(PlannedSlot(start, end, conflict, kind))
        previous = start
    return planned


def create_slots(db: Session, study: Study, condition: Condition, starts: list[datetime]) -> list[Slot]:
    """Create all the slots or none: a start in the past or outside the study's dates refuses the whole
    request with 422, any overlap with 409, naming the offending start."""
    planned = plan_slots(db, study, condition, starts)
    for kind, status_code in (("invalid", 422), ("overlap", 409)):
        refused = next((p for p in planned if p.kind == kind), None)
        if refused is not None:
            raise ServiceError(status_code, refused.conflict or "slot refused")
    slots = [Slot(condition_id=condition.id, study_id=study.id, robot_id=condition.robot_id, start=p.start, end=p.end)
             for p in planned]
    db.add_all(slots)
    db.flush()
    return slots


def pattern_starts(from_date: date, to_date: date, weekdays: list[int], day_start: str, day_end: str,
                   timezone: str, length: timedelta, gap: timedelta, limit: int = 500) -> list[datetime]:
    """The starts of a weekly pattern: on each chosen weekday from `from_date` to `to_date`, slots back to
    back (`gap` apart) from `day_start` until the last one that ends by `day_end`, local time in the IANA
    `timezone` (so daylight-saving changes keep the local hours), returned in UTC."""
    try:
        zone = ZoneInfo(timezone)
    except (ZoneInfoNotFoundError, ValueError, OSError) as exc:
        raise ServiceError(422, f"pattern.timezone: unknown time zone {timezone!r} (use an IANA name such as "
                                "Europe/Berlin)") from exc
    if to_date < from_date:
        raise ServiceError(422, "pattern.to_date must not be before pattern.from_date")
    if (to_date - from_date).days > 366:
        raise ServiceError(422, "pattern: at most a year of days at once")
    open_at, close_at = (time.fromisoformat(day_start), time.fromisoformat(day_end))
    if close_at <= open_at:
        raise ServiceError(422, "pattern.day_end must be after pattern.day_start")
    days = set(weekdays)
    starts: list[datetime] = []
    day = from_date
    while day <= to_date:
        if day.weekday() in days:
            cursor = datetime.combine(day, open_at)
            closing = datetime.combine(day, close_at)
            while cursor + length <= closing:
                starts.append(cursor.replace(tzinfo=zone).astimezone(UTC))
                if len(starts) > limit:
                    raise ServiceError(422, f"pattern: more than {limit} slots; shorten the date range or the day")
                cursor += length + gap
        day += timedelta(days=1)
    if not starts:
        raise ServiceError(422, "pattern: no slot fits (check the weekdays, and that day_start to day_end holds "
                                "at least one session)")
    return starts


def _study_open(study: Study, now: datetime) -> None:
    if now < study.start_date:
        raise conflict(f"study {study.id} has not started yet (starts {study.start_date.isoformat()})")
    if now >= study.end_date:
        raise conflict(f"study {study.id} has ended")


def check_may_take_part(db: Session, study: Study, user: User) -> None:
    if user.is_anonymous and not study.anonymous_allowed:
        raise forbidden(f"study {study.id} does not accept anonymous participants: sign up first")
    open_booking = db.scalar(select(Appointment.id).where(
        Appointment.study_id == study.id, Appointment.user_id == user.id, Appointment.status.in_(OPEN_APPOINTMENT)))
    if open_booking is not None:
        raise conflict(f"you already have an open appointment ({open_booking}) in this study")
    if not study.repeatable:
        done = db.scalar(select(Appointment.id).where(
            Appointment.study_id == study.id, Appointment.user_id == user.id,
            Appointment.status == AppointmentStatus.completed))
        if done is not None:
            raise conflict(f"study {study.id} is not repeatable and you have already taken part")


def book_slot(db: Session, slot: Slot, user: User) -> Appointment:
    study = db.get(Study, slot.study_id)
    assert study is not None
    now = utcnow()
    if slot.start <= now:
        raise conflict(f"slot {slot.id} has already started or is past")
    if now >= study.end_date:
        raise conflict(f"study {study.id} has ended")
    if db.scalar(select(Appointment.id).where(Appointment.slot_claim == slot.id)) is not None:
        raise conflict(f"slot {slot.id} is already booked")
    check_may_take_part(db, study, user)
    appointment = Appointment(slot_id=slot.id, study_id=study.id, user_id=user.id,
                              status=AppointmentStatus.booked, slot_claim=slot.id)
    db.add(appointment)
    db.flush()  # the unique slot_claim turns a concurrent double booking into an IntegrityError
    return appointment


def cancel_appointment(db: Session, appointment: Appointment) -> None:
    if appointment.status != AppointmentStatus.booked:
        raise conflict(f"appointment {appointment.id} is {appointment.status.value}; only a booked one can be cancelled")
    appointment.status = AppointmentStatus.cancelled
    appointment.slot_claim = None
    slot = appointment.slot
    if slot.on_the_fly:  # an on-the-fly slot exists only for this appointment: close it, keep the record
        slot.end = max(slot.start, utcnow())
    entry = db.scalar(select(QueueEntry).where(QueueEntry.appointment_id == appointment.id))
    if entry is not None and entry.status == QueueStatus.ready:
        entry.status = QueueStatus.left


# --- on-the-fly ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Availability:
    condition: Condition | None
    reason: str  # why no condition is available, for the participant


def available_condition(db: Session, study: Study, now: datetime, rng: random.Random | None = None) -> Availability:
    """The condition an on-the-fly session would get now, or why there is none."""
    conditions = list(study.conditions)
    if not conditions:
        return Availability(None, "the study has no conditions yet")
    if not study.parallel_allowed:
        running = db.scalar(select(RobotSession.id).where(
            RobotSession.study_id == study.id, RobotSession.status == SessionStatus.live))
        if running is not None:
            return Availability(None, "a session of this study is running")
        held = db.scalar(select(Appointment.id).join(Slot, Appointment.slot_id == Slot.id).where(
            Appointment.study_id == study.id, Appointment.status == AppointmentStatus.booked,
            Slot.on_the_fly.is_(True)))
        if held is not None:
            return Availability(None, "the robot is being offered to the participant ahead of you")
    length = session_length(study)
    end = now + length if length else None
    reasons: list[str] = []
    free: list[Condition] = []
    for condition in conditions:
        busy = db.scalar(select(RobotSession.id).where(
            RobotSession.robot_id == condition.robot_id, RobotSession.status == SessionStatus.live))
        if busy is not None:
            reasons.append("the robot is in use")
            continue
        if _overlapping_slots(db, now, end, robot_id=condition.robot_id, booked_only=True):
            reasons.append("a booked session on the robot starts before yours would end")
            continue
        free.append(condition)
    if not free:
        return Availability(None, reasons[0] if reasons else "no robot is free")
    counts = dict(db.execute(select(Slot.condition_id, func.count()).where(
        Slot.condition_id.in_([c.id for c in free])).group_by(Slot.condition_id)).all())
    fewest = min(counts.get(c.id, 0) for c in free)
    tied = [c for c in free if counts.get(c.id, 0) == fewest]
    return Availability((rng or random).choice(tied), "")


def join_queue(db: Session, study: Study, user: User, settings: Settings) -> QueueEntry:
    if not study.on_the_fly_allowed:
        raise conflict(f"study {study.id} does not run on-the-fly sessions: book a slot instead")
    _study_open(study, utcnow())
    existing = db.scalar(select(QueueEntry).where(
        QueueEntry.study_id == study.id, QueueEntry.user_id == user.id,
        QueueEntry.status.in_((QueueStatus.waiting, QueueStatus.ready))))
    if existing is not None:
        return existing
    check_may_take_part(db, study, user)
    entry = QueueEntry(study_id=study.id, user_id=user.id, status=QueueStatus.waiting)
    db.add(entry)
    db.flush()
    dispatch_queue(db, study, settings)
    return entry


def leave_queue(db: Session, entry: QueueEntry) -> None:
    if entry.status == QueueStatus.ready and entry.appointment_id is not None:
        appointment = db.get(Appointment, entry.appointment_id)
        if appointment is not None and appointment.status == AppointmentStatus.booked:
            cancel_appointment(db, appointment)
    entry.status = QueueStatus.left


def dispatch_queue(db: Session, study: Study, settings: Settings) -> int:
    """Expire stale offers, then offer free robots to the queue in order. Returns how many were offered."""
    # One dispatcher per study at a time, across processes: a no-op write on the study row takes
    # PostgreSQL's row lock and SQLite's write lock before the queue is read.
    db.execute(update(Study).where(Study.id == study.id).values(id=Study.id)
               .execution_options(synchronize_session=False))
    now = utcnow()
    for entry in db.scalars(select(QueueEntry).where(
            QueueEntry.study_id == study.id, QueueEntry.status == QueueStatus.ready,
            QueueEntry.offer_expires_at <= now)):
        appointment = db.get(Appointment, entry.appointment_id) if entry.appointment_id else None
        if appointment is not None and appointment.status == AppointmentStatus.booked:
            cancel_appointment(db, appointment)
        entry.status = QueueStatus.expired
        entry.note = "you did not begin in time"
        log.info("queue offer to user %d in study %d expired", entry.user_id, study.id)
    offered = 0
    if now >= study.end_date or now < study.start_date:
        return 0
    for entry in db.scalars(select(QueueEntry).where(
            QueueEntry.study_id == study.id, QueueEntry.status == QueueStatus.waiting).order_by(QueueEntry.id)):
        choice = available_condition(db, study, now)
        if choice.condition is None:
            entry.note = choice.reason
            break
        length = session_length(study)
        slot = Slot(condition_id=choice.condition.id, study_id=study.id, robot_id=choice.condition.robot_id,
                    start=now, end=now + length if length else None, on_the_fly=True)
        db.add(slot)
        db.flush()
        appointment = Appointment(slot_id=slot.id, study_id=study.id, user_id=entry.user_id,
                                  status=AppointmentStatus.booked, slot_claim=slot.id)
        db.add(appointment)
        db.flush()
        entry.status = QueueStatus.ready
        entry.appointment_id = appointment.id
        entry.offer_expires_at = now + timedelta(seconds=settings.queue_offer_seconds)
        entry.note = "your turn: begin now"
        offered += 1
        log.info("offered condition %d to user %d (study %d)", choice.condition.id, entry.user_id, study.id)
    db.flush()
    return offered


def queue_position(db: Session, entry: QueueEntry) -> int | None:
    if entry.status != QueueStatus.waiting:
        return None
    ahead = db.scalar(select(func.count()).select_from(QueueEntry).where(
        QueueEntry.study_id == entry.study_id, QueueEntry.status == QueueStatus.waiting, QueueEntry.id < entry.id)) or 0
    return ahead + 1


def estimated_wait_seconds(db: Session, study: Study, position: int, settings: Settings) -> float:
    """Time until the robot that will serve this position frees up: running sessions' remaining time, then
    one session length per participant ahead, spread over the study's robots."""
    length = session_length(study)
    if length is not None:
        per_session = length.total_seconds()
    else:
        durations = [
            (s.ended_at - s.started_at).total_seconds()
            for s in db.scalars(select(RobotSession).where(
                RobotSession.study_id == study.id, RobotSession.ended_at.is_not(None)).order_by(
                RobotSession.id.desc()).limit(20)) if s.ended_at is not None
        ]
        per_session = sum(durations) / len(durations) if durations else settings.unlimited_session_default_minutes * 60
    robots = sorted({c.robot_id for c in study.conditions}) or [0]
    now = utcnow()
    free_in: list[float] = []
    for robot_id in robots:
        live = db.scalar(select(RobotSession).where(
            RobotSession.robot_id == robot_id, RobotSession.status == SessionStatus.live))
        if live is None:
            free_in.append(0.0)
        elif live.ends_at is not None:
            free_in.append(max(0.0, (live.ends_at - now).total_seconds()))
        else:
            free_in.append(max(0.0, per_session - (now - live.started_at).total_seconds()))
    if not study.parallel_allowed:
        free_in = [max(free_in)] if free_in else [0.0]
    free_in.sort()
    lanes = len(free_in)
    index = position - 1
    return free_in[index % lanes] + (index // lanes) * per_session
