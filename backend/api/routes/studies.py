"""Studies, their conditions (study × interface × robot) and their slots."""

from __future__ import annotations

from datetime import timedelta

from fastapi import APIRouter, HTTPException, status
from sqlalchemy import func, select

from backend.api.deps import CurrentUser, ItemId, ResearcherUser, SessionDep, SettingsDep, get_or_404, is_staff
from backend.core.db import utcnow
from backend.models import Appointment, Condition, Robot, RobotSession, Slot, Study
from backend.schemas import (
    ConditionIn,
    ConditionOut,
    Message,
    PointsOut,
    SlotOut,
    SlotsIn,
    StudyIn,
    StudyOut,
    StudyUpdate,
)
from backend.services import scheduling
from backend.services.errors import ServiceError

router = APIRouter(tags=["studies"])


def _study(db: SessionDep, study_id: int) -> Study:
    return get_or_404(db, Study, study_id, "study")


def study_out(study: Study, settings: SettingsDep) -> StudyOut:
    points = PointsOut(grasp=settings.points_per_grasp, placement_hit=settings.points_per_placement_hit,
                       wanted_bonus=settings.points_wanted_bonus)
    return StudyOut.model_validate(study).model_copy(update={"points": points})


def _check_dates(study: Study) -> None:
    if study.end_date <= study.start_date:
        raise ServiceError(422, "end_date must be after start_date")


@router.get("/studies", response_model=list[StudyOut])
def list_studies(user: CurrentUser, db: SessionDep, settings: SettingsDep, include_past: bool = False) -> list[StudyOut]:
    """Studies. Participants see those not yet ended (anonymous participants: only those allowing them);
    researchers see all with `include_past=true`."""
    query = select(Study).order_by(Study.start_date, Study.id)
    if not (is_staff(user) and include_past):
        query = query.where(Study.end_date > utcnow())
    if user.is_anonymous:
        query = query.where(Study.anonymous_allowed.is_(True))
    return [study_out(s, settings) for s in db.scalars(query)]


@router.post("/studies", response_model=StudyOut, status_code=status.HTTP_201_CREATED)
def create_study(body: StudyIn, user: ResearcherUser, db: SessionDep) -> Study:
    """Create a study (researcher)."""
    study = Study(**body.model_dump(), owner_id=user.id)
    _check_dates(study)
    db.add(study)
    db.commit()
    return study


@router.get("/studies/{study_id}", response_model=StudyOut)
def read_study(study_id: ItemId, _: CurrentUser, db: SessionDep, settings: SettingsDep) -> StudyOut:
    """One study with its conditions and what each achievement scores (any logged-in user)."""
    return study_out(_study(db, study_id), settings)


@router.patch("/studies/{study_id}", response_model=StudyOut)
def update_study(study_id: ItemId, body: StudyUpdate, _: ResearcherUser, db: SessionDep) -> Study:
    """Change a study (researcher). The session length cannot change once slots exist."""
    study = _study(db, study_id)
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    if "session_minutes" in changes and changes["session_minutes"] != study.session_minutes:
        if db.scalar(select(Slot.id).where(Slot.study_id == study.id).limit(1)) is not None:
            raise ServiceError(409, "session_minutes cannot change once the study has slots")
    for key, value in changes.items():
        setattr(study, key, value)
    _check_dates(study)
    db.commit()
    return study


@router.delete("/studies/{study_id}", response_model=Message)
def delete_study(study_id: ItemId, _: ResearcherUser, db: SessionDep) -> Message:
    """Delete a study that has no sessions yet (researcher); recorded data is never deleted this way."""
    study = _study(db, study_id)
    if db.scalar(select(RobotSession.id).where(RobotSession.study_id == study.id).limit(1)) is not None:
        raise ServiceError(409, f"study {study.id} has recorded sessions and cannot be deleted; set its end_date instead")
    db.delete(study)
    db.commit()
    return Message(detail=f"study {study_id} deleted")


@router.get("/studies/{study_id}/conditions", response_model=list[ConditionOut])
def list_conditions(study_id: ItemId, _: CurrentUser, db: SessionDep) -> list[Condition]:
    """A study's conditions."""
    return list(_study(db, study_id).conditions)


@router.post("/studies/{study_id}/conditions", response_model=ConditionOut, status_code=status.HTTP_201_CREATED)
def create_condition(study_id: ItemId, body: ConditionIn, _: ResearcherUser, db: SessionDep) -> Condition:
    """Add a condition: an interface variant on a robot (researcher)."""
    study = _study(db, study_id)
    get_or_404(db, Robot, body.robot_id, "robot")
    if any(c.name == body.name for c in study.conditions):
        raise ServiceError(409, f"study {study.id} already has a condition named {body.name!r}")
    condition = Condition(study_id=study.id, **body.model_dump())
    db.add(condition)
    db.commit()
    return condition


@router.delete("/studies/{study_id}/conditions/{condition_id}", response_model=Message)
def delete_condition(study_id: ItemId, condition_id: ItemId, _: ResearcherUser, db: SessionDep) -> Message:
    """Remove a condition that has no slots (researcher)."""
    condition: Condition = get_or_404(db, Condition, condition_id, "condition")
    if condition.study_id != study_id:
        raise HTTPException(404, f"condition {condition_id} not found in study {study_id}")
    if db.scalar(select(Slot.id).where(Slot.condition_id == condition.id).limit(1)) is not None:
        raise ServiceError(409, f"condition {condition_id} has slots; delete them first")
    db.delete(condition)
    db.commit()
    return Message(detail=f"condition {condition_id} deleted")


def slot_out(slot: Slot, booked: bool) -> SlotOut:
    return SlotOut.model_validate(slot).model_copy(update={"booked": booked})


def _booked_ids(db: SessionDep, slot_ids: list[int]) -> set[int]:
    if not slot_ids:
        return set()
    return set(db.scalars(select(Appointment.slot_claim).where(Appointment.slot_claim.in_(slot_ids))))


@router.post("/studies/{study_id}/slots", response_model=list[SlotOut], status_code=status.HTTP_201_CREATED)
def create_slots(study_id: ItemId, body: SlotsIn, _: ResearcherUser, db: SessionDep) -> list[SlotOut]:
    """Create slots in bulk (researcher): explicit `starts`, or a `series` of `count` slots `gap_minutes` apart.

    All or nothing: a start in the past or outside the study's dates, or an overlap (on the robot; in the
    whole study unless it is parallel), refuses the whole request with the offending start named."""
    study = _study(db, study_id)
    condition: Condition = get_or_404(db, Condition, body.condition_id, "condition")
    if condition.study_id != study.id:
        raise ServiceError(422, f"condition {condition.id} belongs to another study")
    if (body.starts is None) == (body.series is None):
        raise ServiceError(422, "send exactly one of `starts` or `series`")
    if body.series is not None:
        step = timedelta(minutes=study.session_minutes + body.series.gap_minutes)
        starts = [body.series.first_start + i * step for i in range(body.series.count)]
    else:
        starts = list(body.starts or [])
    slots = scheduling.create_slots(db, study, condition, starts)
    db.commit()
    return [slot_out(s, False) for s in slots]


@router.get("/studies/{study_id}/slots", response_model=list[SlotOut])
def list_slots(study_id: ItemId, _: CurrentUser, db: SessionDep, upcoming_only: bool = False) -> list[SlotOut]:
    """A study's slots with whether each is booked (who booked it is not shown)."""
    study = _study(db, study_id)
    query = select(Slot).where(Slot.study_id == study.id).order_by(Slot.start)
    if upcoming_only:
        query = query.where(Slot.start > utcnow())
    slots = list(db.scalars(query))
    booked = _booked_ids(db, [s.id for s in slots])
    return [slot_out(s, s.id in booked) for s in slots]


@router.delete("/slots/{slot_id}", response_model=Message)
def delete_slot(slot_id: ItemId, _: ResearcherUser, db: SessionDep) -> Message:
    """Remove an unbooked slot (researcher)."""
    slot: Slot = get_or_404(db, Slot, slot_id, "slot")
    if db.scalar(select(func.count()).select_from(Appointment).where(Appointment.slot_id == slot.id)):
        raise ServiceError(409, f"slot {slot_id} has appointments; cancel them first")
    db.delete(slot)
    db.commit()
    return Message(detail=f"slot {slot_id} deleted")
