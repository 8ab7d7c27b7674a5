"""Studies, their members, conditions (study × interface × robot) and slots."""

from __future__ import annotations

from datetime import datetime, timedelta
from functools import partial
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session, selectinload

from backend.api import access, guards
from backend.api.deps import (
    CurrentUser,
    ItemId,
    ResearcherUser,
    SessionDep,
    SettingsDep,
    get_or_404,
    is_staff,
)
from backend.api.responses import json_response, list_json
from backend.core.config import Settings
from backend.core.db import utcnow
from backend.models import Appointment, Condition, Robot, RobotSession, Slot, Study, StudyMember, User
from backend.schemas import (
    BookingOut,
    ConditionIn,
    ConditionOut,
    MemberIn,
    MemberOut,
    Message,
    PointsOut,
    SlotOut,
    SlotPreview,
    SlotsIn,
    StudyIn,
    StudyOut,
    StudyUpdate,
)
from backend.services import scheduling, study_views
from backend.services.errors import ServiceError

router = APIRouter(tags=["studies"])


def _study(db: Session, study_id: int) -> Study:
    return get_or_404(db, Study, study_id, "study")


def _staff_study(db: Session, user: User, study_id: int) -> Study:
    """The study, for staff who may change it (owner, member, admin): 404 unknown or another's."""
    return access.require_study_access(db, user, study_id)


def _readable_study(db: Session, user: User, study_id: int) -> Study:
    """Participants read any study (to take part); staff only their own studies."""
    if is_staff(user):
        return _staff_study(db, user, study_id)
    return _study(db, study_id)


def study_out(study: Study, settings: Settings, user: User, can_edit: bool) -> StudyOut:
    """``can_edit``: the caller is staff of the study (the routes have checked it)."""
    points = PointsOut(grasp=settings.points_per_grasp, placement_hit=settings.points_per_placement_hit,
                       wanted_bonus=settings.points_wanted_bonus)
    manage = can_edit and access.can_manage_members(user, study)
    return StudyOut.model_validate(study).model_copy(update={"points": points, "can_edit": can_edit,
                                                             "can_manage_members": manage})


def _check_dates(study: Study) -> None:
    if study.end_date <= study.start_date:
        raise ServiceError(422, "end_date must be after start_date")


@router.get("/studies", response_model=list[StudyOut])
async def list_studies(request: Request, user: CurrentUser, db: SessionDep, settings: SettingsDep,
                       include_past: bool = False) -> Response:
    """Studies. Participants see those not yet ended (anonymous participants: only those allowing them).
    Researchers see the studies they own or are members of (admins: all), past ones too with
    `include_past=true`."""
    # every participant sees the same list: it is kept in memory (backend/services/study_views.py)
    key = None if is_staff(user) else ("list", user.is_anonymous)
    views: study_views.StudyViews = request.app.state.study_views
    return json_response(await views.answer(key, partial(_study_list, db, user, settings, include_past)))


def _study_list(db: Session, user: User, settings: Settings, include_past: bool) -> bytes:
    # the conditions of every study in one more query, not one per study
    query = select(Study).options(selectinload(Study.conditions)).order_by(Study.start_date, Study.id)
    if not (is_staff(user) and include_past):
        query = query.where(Study.end_date > utcnow())
    if user.is_anonymous:
        query = query.where(Study.anonymous_allowed.is_(True))
    if is_staff(user):
        query = query.where(access.visible_study_clause(Study.id, user, include_unowned=False))
    body = list_json(StudyOut, [study_out(s, settings, user, can_edit=is_staff(user)) for s in db.scalars(query)])
    db.close()  # the connection goes back on this thread: no trip to another one for the teardown
    return body


@router.post("/studies", response_model=StudyOut, status_code=status.HTTP_201_CREATED)
def create_study(body: StudyIn, user: ResearcherUser, db: SessionDep, settings: SettingsDep) -> StudyOut:
    """Create a study (researcher); the caller owns it."""
    study = Study(**body.model_dump(), owner_id=user.id)
    _check_dates(study)
    db.add(study)
    db.commit()
    return study_out(study, settings, user, can_edit=True)


@router.get("/studies/{study_id}", response_model=StudyOut)
async def read_study(request: Request, study_id: ItemId, user: CurrentUser, db: SessionDep,
                     settings: SettingsDep) -> Response:
    """One study with its conditions and what each achievement scores. Participants read any study;
    researchers their own and those they are members of (404 for another's, as for an unknown id)."""
    key = None if is_staff(user) else ("study", study_id)
    views: study_views.StudyViews = request.app.state.study_views
    return json_response(await views.answer(key, partial(_study_page, db, user, settings, study_id)))


def _study_page(db: Session, user: User, settings: Settings, study_id: int) -> bytes:
    study = _readable_study(db, user, study_id)
    body = study_out(study, settings, user, can_edit=is_staff(user)).model_dump_json().encode()
    db.close()  # the connection goes back on this thread: no trip to another one for the teardown
    return body


@router.patch("/studies/{study_id}", response_model=StudyOut)
def update_study(study_id: ItemId, body: StudyUpdate, user: ResearcherUser, db: SessionDep,
                 settings: SettingsDep) -> StudyOut:
    """Change a study (its owner, a member or an admin). The session length cannot change once slots exist."""
    study = _staff_study(db, user, study_id)
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    if "session_minutes" in changes and changes["session_minutes"] != study.session_minutes:
        if db.scalar(select(Slot.id).where(Slot.study_id == study.id).limit(1)) is not None:
            raise ServiceError(409, "session_minutes cannot change once the study has slots")
    for key, value in changes.items():
        setattr(study, key, value)
    _check_dates(study)
    db.commit()
    return study_out(study, settings, user, can_edit=True)


@router.delete("/studies/{study_id}", response_model=Message)
def delete_study(study_id: ItemId, user: ResearcherUser, db: SessionDep) -> Message:
    """Delete a study that has no sessions yet (its owner, a member or an admin); recorded data is never
    deleted this way."""
    study = _staff_study(db, user, study_id)
    if db.scalar(select(RobotSession.id).where(RobotSession.study_id == study.id).limit(1)) is not None:
        raise ServiceError(409, f"study {study.id} has recorded sessions and cannot be deleted; set its end_date instead")
    db.delete(study)
    db.commit()
    return Message(detail=f"study {study_id} deleted")


# --- members ------------------------------------------------------------------------------------

def _members(db: Session, study: Study) -> list[MemberOut]:
    out: list[MemberOut] = []
    owner = db.get(User, study.owner_id) if study.owner_id is not None else None
    if owner is not None:
        out.append(MemberOut(study_id=study.id, user_id=owner.id, email=owner.email, display_name=owner.display_name,
                             role=owner.role, owner=True, added_at=study.created_at))
    rows = db.execute(select(StudyMember, User).join(User, User.id == StudyMember.user_id)
                      .where(StudyMember.study_id == study.id).order_by(StudyMember.added_at, User.id))
    for member, user in rows:
        out.append(MemberOut(study_id=study.id, user_id=user.id, email=user.email, display_name=user.display_name,
                             role=user.role, owner=False, added_at=member.added_at))
    return out


@router.get("/studies/{study_id}/members", response_model=list[MemberOut])
def list_members(study_id: ItemId, user: ResearcherUser, db: SessionDep) -> list[MemberOut]:
    """Who may see and change the study: its owner first, then the members (owner, members, admins)."""
    return _members(db, _staff_study(db, user, study_id))


@router.post("/studies/{study_id}/members", response_model=list[MemberOut], status_code=status.HTTP_201_CREATED,
             dependencies=[guards.StudyOwner])
def add_member(study_id: ItemId, body: MemberIn, user: ResearcherUser, db: SessionDep) -> list[MemberOut]:
    """Add a researcher, by email, as a member (the owner or an admin). Answers the members now.
    404 no account with that email; 422 the account is a participant's; 409 already the owner or a member."""
    study = _staff_study(db, user, study_id)
    access.require_member_manager(user, study)
    email = body.email.strip()
    member = db.scalar(select(User).where(func.lower(User.email) == email.lower()))
    if member is None:
        raise ServiceError(404, f"email: no account with the email {email!r}")
    if not is_staff(member):
        raise ServiceError(422, f"email: {email} is a participant's account; only researchers and admins can be members")
    if member.id == study.owner_id:
        raise ServiceError(409, f"email: {email} owns study {study.id} already")
    if db.get(StudyMember, (study.id, member.id)) is not None:
        raise ServiceError(409, f"email: {email} is already a member of study {study.id}")
    db.add(StudyMember(study_id=study.id, user_id=member.id))
    db.commit()
    return _members(db, study)


@router.delete("/studies/{study_id}/members/{user_id}", response_model=list[MemberOut])
def remove_member(study_id: ItemId, user_id: ItemId, user: ResearcherUser, db: SessionDep) -> list[MemberOut]:
    """Remove a member (the owner or an admin); the owner cannot be removed. Answers the members now."""
    study = _staff_study(db, user, study_id)
    access.require_member_manager(user, study)
    if user_id == study.owner_id:
        raise ServiceError(409, f"user {user_id} owns study {study.id} and cannot be removed")
    member = db.get(StudyMember, (study.id, user_id))
    if member is None:
        raise HTTPException(404, f"user {user_id} is not a member of study {study.id}")
    db.delete(member)
    db.commit()
    return _members(db, study)


# --- conditions ---------------------------------------------------------------------------------

@router.get("/studies/{study_id}/conditions", response_model=list[ConditionOut])
def list_conditions(study_id: ItemId, user: CurrentUser, db: SessionDep) -> list[Condition]:
    """A study's conditions (participants: any study; staff: their own)."""
    return list(_readable_study(db, user, study_id).conditions)


@router.post("/studies/{study_id}/conditions", response_model=ConditionOut, status_code=status.HTTP_201_CREATED,
             dependencies=[guards.StudyStaff])
def create_condition(study_id: ItemId, body: ConditionIn, user: ResearcherUser, db: SessionDep) -> Condition:
    """Add a condition: an interface variant on a robot (the study's owner, members, admins)."""
    study = _staff_study(db, user, study_id)
    get_or_404(db, Robot, body.robot_id, "robot")
    if any(c.name == body.name for c in study.conditions):
        raise ServiceError(409, f"study {study.id} already has a condition named {body.name!r}")
    condition = Condition(study_id=study.id, **body.model_dump())
    db.add(condition)
    db.commit()
    return condition


@router.delete("/studies/{study_id}/conditions/{condition_id}", response_model=Message)
def delete_condition(study_id: ItemId, condition_id: ItemId, user: ResearcherUser, db: SessionDep) -> Message:
    """Remove a condition that has no slots (the study's owner, members, admins)."""
    _staff_study(db, user, study_id)
    condition: Condition = get_or_404(db, Condition, condition_id, "condition")
    if condition.study_id != study_id:
        raise HTTPException(404, f"condition {condition_id} not found in study {study_id}")
    if db.scalar(select(Slot.id).where(Slot.condition_id == condition.id).limit(1)) is not None:
        raise ServiceError(409, f"condition {condition_id} has slots; delete them first")
    db.delete(condition)
    db.commit()
    return Message(detail=f"condition {condition_id} deleted")


# --- slots --------------------------------------------------------------------------------------

def slot_out(slot: Slot, booked: bool, bookings: list[BookingOut] | None = None) -> SlotOut:
    return SlotOut.model_validate(slot).model_copy(update={"booked": booked, "bookings": bookings})


def _booked_ids(db: Session, slot_ids: list[int]) -> set[int]:
    if not slot_ids:
        return set()
    return set(db.scalars(select(Appointment.slot_claim).where(Appointment.slot_claim.in_(slot_ids))))


def _bookings(db: Session, slot_ids: list[int]) -> dict[int, list[BookingOut]]:
    found: dict[int, list[BookingOut]] = {i: [] for i in slot_ids}
    if not slot_ids:
        return found
    rows = db.execute(select(Appointment, User).join(User, User.id == Appointment.user_id)
                      .where(Appointment.slot_id.in_(slot_ids)).order_by(Appointment.id))
    for appointment, user in rows:
        found[appointment.slot_id].append(BookingOut(
            appointment_id=appointment.id, user_id=user.id, display_name=user.display_name, email=user.email,
            status=appointment.status))
    return found


def _requested_starts(body: SlotsIn, study: Study) -> list[datetime]:
    given = [name for name in ("starts", "series", "pattern") if getattr(body, name) is not None]
    if len(given) != 1:
        raise ServiceError(422, "send exactly one of `starts`, `series` or `pattern`")
    length = scheduling.session_length(study)
    if length is None:
        raise ServiceError(422, "this study has unlimited session length: it runs on-the-fly sessions only, not slots")
    if body.series is not None:
        step = length + timedelta(minutes=body.series.gap_minutes)
        return [body.series.first_start + i * step for i in range(body.series.count)]
    if body.pattern is not None:
        p = body.pattern
        return scheduling.pattern_starts(p.from_date, p.to_date, p.weekdays, p.day_start, p.day_end, p.timezone,
                                         length, timedelta(minutes=p.gap_minutes))
    return list(body.starts or [])


@router.post("/studies/{study_id}/slots", response_model=list[SlotOut] | list[SlotPreview],
             status_code=status.HTTP_201_CREATED,
             responses={200: {"model": list[SlotPreview], "description": "`dry_run=true`: the would-be slots, stored nowhere"},
                        409: {"description": "A slot overlaps another (on the robot, or in a non-parallel study)"}}, dependencies=[guards.StudyStaff])
def create_slots(study_id: ItemId, body: SlotsIn, user: ResearcherUser, db: SessionDep, response: Response,
                 dry_run: Annotated[bool, Query(description="Answer 200 with every would-be slot and its "
                                                            "`conflict`, storing nothing.")] = False,
                 ) -> list[SlotOut] | list[SlotPreview]:
    """Create slots in bulk (the study's owner, members, admins): explicit `starts`, a `series` of `count`
    slots `gap_minutes` apart, or a weekly `pattern` (weekdays between two local times, in the browser's
    IANA time zone, over a date range).

    With `dry_run=true`: 200 with every would-be slot and its `conflict` (null, or why it would be
    refused), nothing stored. Otherwise all or nothing: a start in the past or outside the study's dates
    refuses the whole request with 422, an overlap (on the robot; in the whole study unless it is
    parallel) with 409, the offending start named."""
    study = _staff_study(db, user, study_id)
    condition: Condition = get_or_404(db, Condition, body.condition_id, "condition")
    if condition.study_id != study.id:
        raise ServiceError(422, f"condition_id: condition {condition.id} belongs to another study")
    starts = _requested_starts(body, study)
    if dry_run:
        response.status_code = status.HTTP_200_OK
        return [SlotPreview(start=p.start, end=p.end, condition_id=condition.id, robot_id=condition.robot_id,
                            conflict=p.conflict) for p in scheduling.plan_slots(db, study, condition, starts)]
    slots = scheduling.create_slots(db, study, condition, starts)
    db.commit()
    return [slot_out(s, False, []) for s in slots]


@router.get("/studies/{study_id}/slots", response_model=list[SlotOut])
def list_slots(study_id: ItemId, user: CurrentUser, db: SessionDep, upcoming_only: bool = False) -> list[SlotOut]:
    """A study's slots with whether each is booked. Participants never see who booked; the study's staff
    get `bookings` (who, with the appointment's status: booked, active, completed, missed, cancelled)."""
    study = _readable_study(db, user, study_id)
    query = select(Slot).where(Slot.study_id == study.id).order_by(Slot.start)
    if upcoming_only:
        query = query.where(Slot.start > utcnow())
    slots = list(db.scalars(query))
    ids = [s.id for s in slots]
    booked = _booked_ids(db, ids)
    if not is_staff(user):
        return [slot_out(s, s.id in booked) for s in slots]
    bookings = _bookings(db, ids)
    return [slot_out(s, s.id in booked, bookings[s.id]) for s in slots]


@router.delete("/slots/{slot_id}", response_model=Message)
def delete_slot(slot_id: ItemId, user: ResearcherUser, db: SessionDep) -> Message:
    """Remove an unbooked slot (the study's owner, members, admins)."""
    slot: Slot = get_or_404(db, Slot, slot_id, "slot")
    access.require_row_access(db, user, slot.study_id, f"slot {slot_id}")
    if db.scalar(select(func.count()).select_from(Appointment).where(Appointment.slot_id == slot.id)):
        raise ServiceError(409, f"slot {slot_id} has appointments; cancel them first")
    db.delete(slot)
    db.commit()
    return Message(detail=f"slot {slot_id} deleted")
