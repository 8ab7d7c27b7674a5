"""Robot sessions: state and score, ending, and RMS-style session logs."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import select

from backend.api.deps import CurrentUser, ItemId, OptionalRobot, OptionalUser, SessionDep, SettingsDep, get_or_404, is_staff
from backend.models import Grasp, RobotSession, SessionLog
from backend.schemas import GraspSummary, LogIn, LogOut, SessionOut
from backend.services import sessions
from backend.services.errors import ServiceError, forbidden

router = APIRouter(prefix="/sessions", tags=["sessions"])


def _visible_session(db: SessionDep, session_id: int, user: CurrentUser, settings: SettingsDep) -> RobotSession:
    session: RobotSession = get_or_404(db, RobotSession, session_id, "session")
    if session.user_id != user.id and not is_staff(user):
        raise forbidden(f"session {session_id} belongs to another participant")
    if sessions.end_if_time_up(db, session, settings):
        db.commit()
    return session


def session_out(db: SessionDep, session: RobotSession, settings: SettingsDep) -> SessionOut:
    grasps = db.scalars(select(Grasp).where(Grasp.session_id == session.id).order_by(Grasp.id))
    return SessionOut.model_validate(session).model_copy(update={
        "score": sessions.score(db, session, settings),
        "grasps": [GraspSummary.model_validate(g) for g in grasps],
    })


@router.get("", response_model=list[SessionOut])
def list_sessions(user: CurrentUser, db: SessionDep, settings: SettingsDep, study_id: ItemId | None = None,
                  all_users: bool = False) -> list[SessionOut]:
    """Your sessions, newest first; researchers may pass `all_users=true`."""
    query = select(RobotSession).order_by(RobotSession.id.desc()).limit(200)
    if not (all_users and is_staff(user)):
        query = query.where(RobotSession.user_id == user.id)
    if study_id is not None:
        query = query.where(RobotSession.study_id == study_id)
    return [session_out(db, s, settings) for s in db.scalars(query)]


@router.get("/{session_id}", response_model=SessionOut)
def read_session(session_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep) -> SessionOut:
    """A session with its score and grasps (its participant or a researcher)."""
    return session_out(db, _visible_session(db, session_id, user, settings), settings)


@router.post("/{session_id}/end", response_model=SessionOut)
def end_session(session_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep) -> SessionOut:
    """End a session early (its participant or a researcher). Ending an ended session changes nothing."""
    session = _visible_session(db, session_id, user, settings)
    sessions.end(db, session, "ended_by_participant" if session.user_id == user.id else "ended_by_researcher", settings)
    db.commit()
    return session_out(db, session, settings)


@router.post("/{session_id}/logs", response_model=LogOut, status_code=201)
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
    """A session's log entries in order."""
    session = _visible_session(db, session_id, user, settings)
    return list(db.scalars(select(SessionLog).where(SessionLog.session_id == session.id).order_by(SessionLog.id)))
