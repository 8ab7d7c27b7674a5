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
from datetime import datetime, timedelta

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


def create_slots(db: Session, study: Study, condition: Condition, starts: list[datetime]) -> list[Slot]:
    """Create all the slots or none: any overlap or out-of-range start refuses the whole request."""
    length = session_length(study)
    if length is None:
        raise ServiceError(422, "this study has unlimited session length: it runs on-the-fly sessions only, not slots")
    if not starts:
        raise ServiceError(422, "no slot starts given: send `starts` or a `series`")
    now = utcnow()
    wanted = sorted(starts)
    for start in wanted:
        end = start + length
        if start < now:
            raise ServiceError(422, f"slot start {start.isoformat()} is in the past")
        if start < study.start_date or end > study.end_date:
            raise ServiceError(422, f"slot {start.isoformat()}–{end.isoformat()} lies outside the study's dates "
                                    f"({study.start_date.isoformat()} to {study.end_date.isoformat()})")
    for earlier, later in zip(wanted, wanted[1:]):
        if later < earlier + length:
            raise conflict(f"the requested slots at {earlier.isoformat()} and {later.isoformat()} overlap")
    for start in wanted:
        end = start + length
        clash = _overlapping_slots(db, start, end, robot_id=condition.robot_id)
        if clash:
            raise conflict(f"slot at {start.isoformat()} overlaps slot {clash[0].id} on robot {condition.robot_id}")
        if not study.parallel_allowed:
            clash = _overlapping_slots(db, start, end, study_id=study.id)
            if clash:
                raise conflict(f"slot at {start.isoformat()} overlaps slot {clash[0].id}; the study is not parallel")
    slots = [Slot(condition_id=condition.id, study_id=study.id, robot_id=condition.robot_id, start=s, end=s + length)
             for s in wanted]
    db.add_all(slots)
    db.flush()
    return slots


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
