"""Robot sessions: state and score, live monitoring and watching, ending, and RMS-style session logs."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Body, Query, Request
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.api import access, guards
from backend.api.deps import (
    CurrentUser,
    ItemId,
    OptionalRobot,
    OptionalUser,
    ResearcherUser,
    SessionDep,
    SettingsDep,
    get_or_404,
    is_staff,
)
from backend.api.routes.auth import client_ip
from backend.core.config import Settings
from backend.core.db import utcnow
from backend.models import Condition, Grasp, Robot, RobotSession, SessionLog, SessionStatus, User
from backend.schemas import GraspSummary, LogIn, LogOut, MacOut, SessionEndIn, SessionOut, WatchOut
from backend.services import sessions
from backend.services.errors import ServiceError, conflict

router = APIRouter(prefix="/sessions", tags=["sessions"])


def _visible_session(db: Session, session_id: int, user: User, settings: Settings) -> RobotSession:
    """Its participant, or staff of its study; 404 for anyone else, as if it did not exist."""
    session: RobotSession = get_or_404(db, RobotSession, session_id, "session")
    if session.user_id != user.id:
        if not is_staff(user):
            raise access.not_found(f"session {session_id}")
        access.require_row_access(db, user, session.study_id, f"session {session_id}")
    if sessions.end_if_time_up(db, session, settings):
        db.commit()
    return session


def session_outs(db: Session, found: list[RobotSession], settings: Settings) -> list[SessionOut]:
    """The sessions with their score, grasps and names, in a fixed number of queries however many."""
    ids = [s.id for s in found]
    if not ids:
        return []
    grasps: dict[int, list[Grasp]] = {i: [] for i in ids}
    for grasp in db.scalars(select(Grasp).where(Grasp.session_id.in_(ids)).order_by(Grasp.id)):
        if grasp.session_id is not None:
            grasps[grasp.session_id].append(grasp)
    points = sessions.scores(db, ids, settings)
    users = {u.id: u for u in db.scalars(select(User).where(User.id.in_({s.user_id for s in found})))}
    conditions = dict(db.execute(select(Condition.id, Condition.name).where(
        Condition.id.in_({s.condition_id for s in found}))).all())
    robots = dict(db.execute(select(Robot.id, Robot.name).where(Robot.id.in_({s.robot_id for s in found}))).all())
    now = utcnow()
    out = []
    for session in found:
        participant = users.get(session.user_id)
        seconds_left = None
        if session.status == SessionStatus.live and session.ends_at is not None:
            seconds_left = max(0.0, (session.ends_at - now).total_seconds())
        fields = {name: getattr(session, name) for name in (
            "id", "appointment_id", "study_id", "condition_id", "robot_id", "user_id", "status", "started_at",
            "ends_at", "ended_at", "end_reason")}
        out.append(SessionOut(
            **fields,
            score=points[session.id],
            grasps=[GraspSummary.model_validate(g) for g in grasps[session.id]],
            grasp_count=len(grasps[session.id]),
            participant=(participant.display_name or participant.email or f"participant {participant.id}")
            if participant else None,
            condition=conditions.get(session.condition_id),
            robot=robots.get(session.robot_id),
            seconds_left=seconds_left,
        ))
    return out


def session_out(db: Session, session: RobotSession, settings: Settings) -> SessionOut:
    return session_outs(db, [session], settings)[0]


@router.get("", response_model=list[SessionOut])
def list_sessions(user: CurrentUser, db: SessionDep, settings: SettingsDep, study_id: ItemId | None = None,
                  all_users: bool = False,
                  status: Annotated[Literal["live", "ended"] | None, Query(
                      description="Only live (running now) or ended sessions.")] = None,
                  limit: Annotated[int, Query(ge=1, le=500)] = 200) -> list[SessionOut]:
    """Your sessions, newest first. Researchers with `all_users=true` or a `status` (e.g. `status=live`,
    the live monitor) see everyone's sessions in their studies (admins: all studies)."""
    query = select(RobotSession).order_by(RobotSession.id.desc()).limit(limit)
    if is_staff(user) and (all_users or status is not None):
        query = query.where(access.visible_study_clause(RobotSession.study_id, user, include_unowned=False))
    else:
        query = query.where(RobotSession.user_id == user.id)
    if study_id is not None:
        query = query.where(RobotSession.study_id == study_id)
    if status is not None:
        query = query.where(RobotSession.status == SessionStatus(status))
    found = list(db.scalars(query))
    # A session past its end is reported ended, even before the reaper's next pass.
    if [s for s in found if sessions.end_if_time_up(db, s, settings)]:
        db.commit()
        if status == "live":
            found = [s for s in found if s.status == SessionStatus.live]
    return session_outs(db, found, settings)


@router.get("/{session_id}", response_model=SessionOut)
def read_session(session_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep) -> SessionOut:
    """A session with its score and grasps (its participant, or staff of its study)."""
    return session_out(db, _visible_session(db, session_id, user, settings), settings)


@router.post("/{session_id}/end", response_model=SessionOut)
def end_session(session_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep,
                body: Annotated[SessionEndIn | None, Body()] = None) -> SessionOut:
    """End a session early: its participant, or staff of its study (any session of their studies). An
    optional `{"reason": "…"}` is stored after the cause: `end_reason` is `ended_by_researcher: <reason>`
    (or `ended_by_participant…`). Ending an ended session changes nothing."""
    session = _visible_session(db, session_id, user, settings)
    cause = "ended_by_participant" if session.user_id == user.id else "ended_by_researcher"
    reason = (body.reason or "").strip() if body is not None else ""
    sessions.end(db, session, f"{cause}: {reason}" if reason else cause, settings)
    db.commit()
    return session_out(db, session, settings)


@router.post("/{session_id}/watch", response_model=WatchOut)
def watch_session(session_id: ItemId, request: Request, user: ResearcherUser, db: SessionDep,
                  settings: SettingsDep) -> WatchOut:
    """Watch a live session (staff of its study): the robot's URL and rosauth MAC fields with
    `level: "watch"`, valid until the session ends. The bridge lets a watcher see the cameras and the
    robot's state and refuses it every control op. 409 when the session is not live."""
    session = _visible_session(db, session_id, user, settings)
    if session.status != SessionStatus.live:
        raise conflict(f"session {session_id} has ended ({session.end_reason}); only a live session can be watched")
    robot: Robot = get_or_404(db, Robot, session.robot_id, "robot")
    mac = sessions.session_mac(db, session, robot, client_ip(request), "watch", settings)
    db.commit()
    return WatchOut(session_id=session.id, robot_url=robot.bridge_url, robot_id=robot.id, ends_at=session.ends_at,
                    auth=MacOut(**mac.as_dict()))


@router.post("/{session_id}/logs", response_model=LogOut, status_code=201, dependencies=[guards.SessionLogger])
def add_log(session_id: ItemId, body: LogIn, db: SessionDep, settings: SettingsDep, user: OptionalUser,
            robot: OptionalRobot) -> SessionLog:
    """Record a log entry (RMS `logs`): the session's participant or its robot, only while it is live."""
    session: RobotSession = get_or_404(db, RobotSession, session_id, "session")
    if not ((user is not None and user.id == session.user_id) or (robot is not None and robot.id == session.robot_id)):
        raise ServiceError(403 if user or robot else 401, "only the session's participant or robot may log to it")
    sessions.end_if_time_up(db, session, settings)
    row = sessions.add_log(db, session, body.type, body.label, body.entry)
    db.commit()
    return row


@router.get("/{session_id}/logs", response_model=list[LogOut])
def list_logs(session_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep) -> list[SessionLog]:
    """A session's log entries in order (its participant, or staff of its study)."""
    session = _visible_session(db, session_id, user, settings)
    return list(db.scalars(select(SessionLog).where(SessionLog.session_id == session.id).order_by(SessionLog.id)))

