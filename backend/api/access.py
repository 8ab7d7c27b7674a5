"""Who may see and change which study's data: the one place the ownership rules live.

- A study belongs to its owner and the researchers the owner added as members (``study_members``).
- Researchers see and change only those studies, and those studies' sessions, grasps, models, merges,
  merge classifiers, jobs, evaluations and exports; admins see everything.
- Rows that belong to no study (a dataset imported without ``--study``, a global model build) are
  visible to every researcher; starting work over every study's data at once is admin-only.
- Participants get 403 on every staff endpoint (``require_researcher``, in ``deps``): a refusal for
  their role, given before anything is looked up, so it tells nothing about which ids exist.
- Another researcher's study, and every row of it, is 404 with the same words as an id that does not
  exist (GitHub's rule): a refusal must not confirm that the id is someone's.

Listing endpoints filter with :func:`visible_study_clause`, so they never leak another study's rows.
"""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import ColumnElement, Select, false, or_, select, true, union
from sqlalchemy.orm import Session

from backend.api.deps import is_staff
from backend.models import Appointment, QueueEntry, RobotSession, Role, Study, StudyMember, User
from backend.services.errors import forbidden


def is_admin(user: User) -> bool:
    return user.role == Role.admin


def study_ids_query(user: User) -> Select[Any]:
    """The ids of the studies the researcher owns or is a member of (a subquery for ``IN``)."""
    owned = select(Study.id).where(Study.owner_id == user.id)
    joined = select(StudyMember.study_id).where(StudyMember.user_id == user.id)
    return select(union(owned, joined).subquery().c[0])


def accessible_study_ids(db: Session, user: User) -> set[int] | None:
    """The studies this user may see as staff; None means every study (admins). Participants: none."""
    if is_admin(user):
        return None
    if not is_staff(user):
        return set()
    return set(db.scalars(study_ids_query(user)))


def visible_study_clause(column: Any, user: User, *, include_unowned: bool = True) -> ColumnElement[bool]:
    """A WHERE clause on a ``study_id`` column: the rows of the user's studies (all for admins), plus
    rows with no study when ``include_unowned``."""
    if is_admin(user):
        return true()
    if not is_staff(user):
        return false()
    clause = column.in_(study_ids_query(user))
    return or_(clause, column.is_(None)) if include_unowned else clause


def can_access_study(db: Session, user: User, study_id: int | None) -> bool:
    """Whether this staff user may see and change the study's data (no study: every researcher may)."""
    if not is_staff(user):
        return False
    if study_id is None or is_admin(user):
        return True
    study = db.get(Study, study_id)
    if study is None:
        return False
    if study.owner_id == user.id:
        return True
    return db.get(StudyMember, (study_id, user.id)) is not None


def takes_part(db: Session, user: User, study_id: int) -> bool:
    """Whether the participant takes part in the study: a booking, a place in its queue or a session."""
    return any(db.scalar(select(model.id).where(model.study_id == study_id, model.user_id == user.id).limit(1))
               is not None for model in (RobotSession, Appointment, QueueEntry))


def not_found(what: str) -> HTTPException:
    """The one answer for an id that does not exist and for one that is someone else's."""
    return HTTPException(status.HTTP_404_NOT_FOUND, f"{what} not found")


def require_staff(user: User) -> None:
    if not is_staff(user):
        raise forbidden("this needs a researcher or admin account")


def require_study_access(db: Session, user: User, study_id: int) -> Study:
    """The study, if this staff user may see and change it: 403 for a participant (before any lookup),
    404 when it does not exist or is another researcher's."""
    require_staff(user)
    study = db.get(Study, study_id)
    if study is None or not can_access_study(db, user, study.id):
        raise not_found(f"study {study_id}")
    return study


def require_row_access(db: Session, user: User, study_id: int | None, what: str) -> None:
    """403 for a participant; 404 (as if it did not exist) unless the staff user may see a row of this
    study (``what`` names the row, e.g. "grasp 7")."""
    require_staff(user)
    if not can_access_study(db, user, study_id):
        raise not_found(what)


def require_global_scope(user: User, what: str) -> None:
    """Work over every study's data at once (no ``study_id``) is for admins; researchers name their study."""
    if not is_admin(user):
        raise forbidden(f"{what} over every study's data is admin-only: send the `study_id` of one of your studies")


def can_manage_members(user: User, study: Study) -> bool:
    return is_admin(user) or study.owner_id == user.id


def require_member_manager(user: User, study: Study) -> None:
    if not can_manage_members(user, study):
        raise forbidden(f"only study {study.id}'s owner or an admin may change its members")


def job_study_id(params: dict[str, Any] | None) -> int | None:
    """The study a job works on (``params["study_id"]``), None for one over every study's data."""
    value = (params or {}).get("study_id")
    return value if isinstance(value, int) else None


def require_job_access(db: Session, user: User, job_id: int, params: dict[str, Any] | None, what: str = "job") -> None:
    """403 unless the job's study is the caller's (jobs over every study are visible to all staff)."""
    require_row_access(db, user, job_study_id(params), f"{what} {job_id}")
