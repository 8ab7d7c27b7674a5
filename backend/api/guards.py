"""Access checks that run before a route reads its body: a caller who may not touch the rows named in
the path is refused (403 for the role, 404 for someone else's rows) whatever it sent, so a malformed
body never tells a stranger that an id exists. FastAPI runs a route's dependencies before it
validates the body; each guard here is one, used as ``dependencies=[...]`` on the route."""

from __future__ import annotations

from fastapi import Depends
from sqlalchemy import select

from backend.api import access
from backend.api.deps import CurrentUser, ItemId, OptionalRobot, OptionalUser, ResearcherUser, SessionDep, not_logged_in
from backend.models import CanonicalObject, Condition, MergeCandidate, ObjectModelRow, RobotSession, Study


def _study_staff(study_id: ItemId, user: ResearcherUser, db: SessionDep) -> None:
    access.require_study_access(db, user, study_id)


def _study_owner(study_id: ItemId, user: ResearcherUser, db: SessionDep) -> None:
    access.require_member_manager(user, access.require_study_access(db, user, study_id))


def visible_object(db: SessionDep, user: ResearcherUser, object_id: int) -> CanonicalObject:
    """The object, for staff of its study (any researcher for one with no study); 404 otherwise."""
    access.require_staff(user)
    obj = db.get(CanonicalObject, object_id)
    if obj is None or not access.can_access_study(db, user, obj.study_id):
        raise access.not_found(f"object {object_id}")
    return obj


def _object_staff(object_id: ItemId, user: ResearcherUser, db: SessionDep) -> None:
    visible_object(db, user, object_id)


def _candidate_staff(candidate_id: ItemId, user: ResearcherUser, db: SessionDep) -> None:
    candidate = db.get(MergeCandidate, candidate_id)
    if candidate is None or not access.can_access_study(db, user, candidate.study_id):
        raise access.not_found(f"merge candidate {candidate_id}")


def robot_serves_study(db: SessionDep, robot_id: int, study_id: int | None) -> bool:
    """Whether the robot runs one of the study's conditions (every robot serves rows of no study)."""
    if study_id is None:
        return True
    return db.scalar(select(Condition.id).where(Condition.study_id == study_id, Condition.robot_id == robot_id)
                     .limit(1)) is not None


def _model_outcome_caller(model_id: ItemId, db: SessionDep, user: OptionalUser, robot: OptionalRobot) -> None:
    """The robot that executes a model's grasps (one of its study's robots), or the study's staff."""
    row = db.get(ObjectModelRow, model_id)
    if user is None and robot is None:
        raise not_logged_in()
    if robot is not None and user is None:
        if row is None or not robot_serves_study(db, robot.id, row.study_id):
            raise access.not_found(f"model {model_id}")
        return
    assert user is not None
    access.require_staff(user)
    if row is None or not access.can_access_study(db, user, row.study_id):
        raise access.not_found(f"model {model_id}")


def _session_logger(session_id: ItemId, db: SessionDep, user: OptionalUser, robot: OptionalRobot) -> None:
    """The session's participant or its robot's bridge."""
    if user is None and robot is None:
        raise not_logged_in()
    session = db.get(RobotSession, session_id)
    mine = session is not None and ((user is not None and user.id == session.user_id)
                                    or (robot is not None and robot.id == session.robot_id))
    if not mine:
        raise access.not_found(f"session {session_id}")


def _study_visible(study_id: ItemId, db: SessionDep, user: CurrentUser) -> None:
    """Participants see every study; staff only their own (another researcher's is 404)."""
    study = db.get(Study, study_id)
    if study is None or (access.is_staff(user) and not access.can_access_study(db, user, study.id)):
        raise access.not_found(f"study {study_id}")


StudyStaff = Depends(_study_staff)
StudyOwner = Depends(_study_owner)
ObjectStaff = Depends(_object_staff)
CandidateStaff = Depends(_candidate_staff)
ModelOutcomeCaller = Depends(_model_outcome_caller)
SessionLogger = Depends(_session_logger)
StudyVisible = Depends(_study_visible)
# The same login dependencies as the routes' own (FastAPI resolves each once per request): a second,
# different one would attach the cached user to the request's database session twice.
