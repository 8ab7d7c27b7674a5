"""Robot sessions: beginning one (robot URL + MAC), ending it, and the server-side session timer."""

from __future__ import annotations

import json
import logging
import threading
from datetime import datetime, timedelta

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from backend.core.config import Settings
from backend.core.db import utcnow
from backend.core.security import MacFields, issue_mac
from backend.models import (
    Appointment,
    AppointmentStatus,
    Grasp,
    LogType,
    QueueEntry,
    QueueStatus,
    Robot,
    RobotSession,
    SessionGrant,
    SessionLog,
    SessionStatus,
    Slot,
    Study,
    User,
)
from backend.services import scheduling
from backend.services.errors import ServiceError, conflict

log = logging.getLogger(__name__)


def robot_dest(robot: Robot) -> str:
    """The MAC's ``dest`` field: which robot the access is for."""
    return f"robot:{robot.id}"


def session_mac(db: Session, session: RobotSession, robot: Robot, client_ip: str, level: str,
                settings: Settings) -> MacFields:
    """Fresh MAC fields for the session, remembered by their ``rand`` so the bridge can check them."""
    now = utcnow()
    end = session.ends_at or now + timedelta(minutes=settings.unlimited_session_mac_minutes)
    fields = issue_mac(robot.secret, client_ip, robot_dest(robot), level, int(now.timestamp()), int(end.timestamp()))
    db.add(SessionGrant(rand=fields.rand, session_id=session.id, robot_id=robot.id))
    db.flush()
    return fields


def begin(db: Session, appointment: Appointment, user: User, settings: Settings) -> RobotSession:
    """Start (or resume) the appointment's session: only its owner, only inside the slot's window."""
    if appointment.user_id != user.id:
        raise ServiceError(404, f"appointment {appointment.id} not found")
    slot: Slot = appointment.slot
    now = utcnow()
    live = db.scalar(select(RobotSession).where(RobotSession.appointment_id == appointment.id))
    if live is not None:
        end_if_time_up(db, live, settings)
        if live.status == SessionStatus.live:
            return live
        raise conflict(f"the session of appointment {appointment.id} has ended ({live.end_reason})")
    if appointment.status != AppointmentStatus.booked:
        raise conflict(f"appointment {appointment.id} is {appointment.status.value}")
    if now < slot.start:
        raise conflict(f"appointment {appointment.id} starts at {slot.start.isoformat()}; it is too early to begin")
    if slot.end is not None and now >= slot.end:
        raise conflict(f"appointment {appointment.id} ended at {slot.end.isoformat()}; its time window has passed")
    busy = db.scalar(select(RobotSession.id).where(
        RobotSession.robot_id == slot.robot_id, RobotSession.status == SessionStatus.live))
    if busy is not None:
        raise conflict(f"robot {slot.robot_id} is busy with another session; try again shortly")
    session = RobotSession(appointment_id=appointment.id, study_id=appointment.study_id, condition_id=slot.condition_id,
                           robot_id=slot.robot_id, user_id=user.id, status=SessionStatus.live, started_at=now,
                           ends_at=slot.end)
    db.add(session)
    appointment.status = AppointmentStatus.active
    entry = db.scalar(select(QueueEntry).where(QueueEntry.appointment_id == appointment.id))
    if entry is not None:
        entry.status = QueueStatus.started
        entry.note = ""
    db.flush()
    log.info("session %d began: user %d on robot %d until %s", session.id, user.id, slot.robot_id, slot.end)
    return session


def end(db: Session, session: RobotSession, reason: str, settings: Settings, at: datetime | None = None) -> bool:
    """End a live session (idempotent). Frees an on-the-fly slot and lets the queue move on."""
    if session.status != SessionStatus.live:
        return False
    now = at or utcnow()
    session.status = SessionStatus.ended
    session.ended_at = now
    session.end_reason = reason
    appointment = session.appointment
    appointment.status = AppointmentStatus.completed
    slot = appointment.slot
    if slot.on_the_fly and (slot.end is None or slot.end > now):
        slot.end = now
    db.flush()
    log.info("session %d ended: %s", session.id, reason)
    study = db.get(Study, session.study_id)
    if study is not None and study.on_the_fly_allowed:
        scheduling.dispatch_queue(db, study, settings)
    return True


def end_if_time_up(db: Session, session: RobotSession, settings: Settings) -> bool:
    if session.status == SessionStatus.live and session.ends_at is not None and session.ends_at <= utcnow():
        return end(db, session, "time_up", settings, at=session.ends_at)
    return False


def scores(db: Session, session_ids: list[int], settings: Settings) -> dict[int, float]:
    """Points per session, for many sessions in one query: each successful pickup, each placement in
    the highlighted section, bonuses for wanted objects. Only the robot's grasp records count (the
    bridge reports pickups and placements; the server awards the bonuses): a `score` log entry, which
    the participant's page may post, stays a log entry for the export and never changes the score."""
    totals = {sid: 0.0 for sid in session_ids}
    if not session_ids:
        return totals
    for sid, successes, hits, bonus in db.execute(select(
            Grasp.session_id,
            func.count().filter(Grasp.success.is_(True)),
            func.count().filter(Grasp.placement_hit.is_(True)),
            func.coalesce(func.sum(Grasp.bonus_points), 0)).where(
            Grasp.session_id.in_(session_ids)).group_by(Grasp.session_id)):
        if sid is None:
            continue
        totals[sid] += (successes or 0) * settings.points_per_grasp + (hits or 0) * settings.points_per_placement_hit \
            + (bonus or 0)
    return totals


def score(db: Session, session: RobotSession, settings: Settings) -> float:
    """One session's points (see :func:`scores`)."""
    return scores(db, [session.id], settings)[session.id]


def add_log(db: Session, session: RobotSession, log_type: LogType, label: str, entry: object) -> SessionLog:
    if session.status != SessionStatus.live:
        raise conflict(f"session {session.id} is not live; logs are accepted only during a session")
    if log_type in (LogType.numeric, LogType.score):
        if isinstance(entry, bool) or not isinstance(entry, (int, float)) or entry != entry or abs(entry) == float("inf"):
            raise ServiceError(422, f"entry: a {log_type.value} log needs a finite number")
        text = repr(float(entry))
    elif log_type == LogType.string:
        if not isinstance(entry, str):
            raise ServiceError(422, "entry: a string log needs a string")
        if "\x00" in entry or len(entry) > 10_000:
            raise ServiceError(422, "entry: at most 10,000 characters and no NUL")
        text = entry
    else:
        text = json.dumps(entry)
        if len(text) > 100_000 or "\\u0000" in text:
            raise ServiceError(422, "entry: JSON over 100 kB or containing NUL")
    row = SessionLog(session_id=session.id, type=log_type, label=label, entry=text)
    db.add(row)
    db.flush()
    return row


def reap_once(db: Session, settings: Settings) -> int:
    """End every session whose time is up, mark missed appointments, move the queues. Returns sessions ended."""
    now = utcnow()
    ended = 0
    for session in db.scalars(select(RobotSession).where(
            RobotSession.status == SessionStatus.live, RobotSession.ends_at.is_not(None), RobotSession.ends_at <= now)):
        ended += end_if_time_up(db, session, settings)
    for appointment in db.scalars(select(Appointment).join(Slot, Appointment.slot_id == Slot.id).where(
            Appointment.status == AppointmentStatus.booked, Slot.end.is_not(None), Slot.end <= now)):
        appointment.status = AppointmentStatus.missed
    study_ids = set(db.scalars(select(QueueEntry.study_id).where(
        QueueEntry.status.in_((QueueStatus.waiting, QueueStatus.ready)))))
    for study_id in study_ids:
        study = db.get(Study, study_id)
        if study is not None:
            scheduling.dispatch_queue(db, study, settings)
    db.commit()
    return ended


class SessionReaper:
    """A background thread that enforces the session timer whatever the browser does."""

    def __init__(self, make_session: sessionmaker[Session], settings: Settings) -> None:
        self._make_session = make_session
        self._settings = settings
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="session-reaper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(self._settings.session_reaper_interval_seconds):
            try:
                with self._make_session() as db:
                    reap_once(db, self._settings)
            except Exception:  # keep the timer alive through a transient database fault
                log.exception("session reaper pass failed")
