"""Canonical objects, and the crowd labels (aliases) mapped onto them."""

from __future__ import annotations

from fastapi import APIRouter, status
from sqlalchemy import select, update

from backend.api import access
from backend.api.deps import CurrentUser, ItemId, ResearcherUser, SessionDep, SettingsDep, get_or_404, is_staff
from backend.models import CanonicalObject, Grasp, Study
from backend.schemas import ObjectIn, ObjectOut, WantedOut
from backend.services.errors import conflict
from backend.services.wanted import wanted_objects

router = APIRouter(prefix="/objects", tags=["objects"])


def _apply_aliases(db: SessionDep, obj: CanonicalObject) -> None:
    """Attach every still-unmapped grasp whose label is the object's name or an alias."""
    names = {obj.name.lower(), *(a.lower() for a in obj.aliases)}
    ids = [g.id for g in db.scalars(select(Grasp).where(Grasp.object_id.is_(None), Grasp.raw_label.is_not(None)))
           if g.raw_label is not None and g.raw_label.strip().lower() in names]
    if ids:
        db.execute(update(Grasp).where(Grasp.id.in_(ids)).values(object_id=obj.id))


@router.get("", response_model=list[ObjectOut])
def list_objects(_: CurrentUser, db: SessionDep) -> list[CanonicalObject]:
    """All canonical objects."""
    return list(db.scalars(select(CanonicalObject).order_by(CanonicalObject.name)))


@router.post("", response_model=ObjectOut, status_code=status.HTTP_201_CREATED)
def create_object(body: ObjectIn, _: ResearcherUser, db: SessionDep) -> CanonicalObject:
    """Add a canonical object (researcher); unmapped grasps labelled with its name or aliases are mapped to it."""
    if db.scalar(select(CanonicalObject.id).where(CanonicalObject.name == body.name)) is not None:
        raise conflict(f"an object named {body.name!r} already exists")
    obj = CanonicalObject(name=body.name, description=body.description, aliases=sorted(set(body.aliases)))
    db.add(obj)
    db.flush()
    _apply_aliases(db, obj)
    db.commit()
    return obj


@router.get("/{object_id}", response_model=ObjectOut)
def read_object(object_id: ItemId, _: CurrentUser, db: SessionDep) -> CanonicalObject:
    """One canonical object."""
    return get_or_404(db, CanonicalObject, object_id, "object")


@router.put("/{object_id}", response_model=ObjectOut)
def replace_object(object_id: ItemId, body: ObjectIn, _: ResearcherUser, db: SessionDep) -> CanonicalObject:
    """Rename an object or change its aliases (researcher); newly matching unmapped grasps are mapped."""
    obj: CanonicalObject = get_or_404(db, CanonicalObject, object_id, "object")
    clash = db.scalar(select(CanonicalObject.id).where(CanonicalObject.name == body.name))
    if clash is not None and clash != obj.id:
        raise conflict(f"an object named {body.name!r} already exists")
    obj.name, obj.description, obj.aliases = body.name, body.description, sorted(set(body.aliases))
    db.flush()
    _apply_aliases(db, obj)
    db.commit()
    return obj


wanted_router = APIRouter(tags=["objects"])


@wanted_router.get("/studies/{study_id}/wanted", response_model=list[WantedOut])
def study_wanted(study_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep) -> list[WantedOut]:
    """The objects this study's database needs most (fewest views so far): a pickup of one earns
    `bonus_points` on top of the usual points. Empty until researchers define canonical objects.
    Participants read any study's; researchers their own studies'."""
    if is_staff(user):
        access.require_study_access(db, user, study_id)
    else:
        get_or_404(db, Study, study_id, "study")
    return [WantedOut(**w.__dict__) for w in wanted_objects(db, study_id, settings)]
