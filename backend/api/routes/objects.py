"""Canonical objects, each one study's, and the crowd labels (aliases) mapped onto them.

An object belongs to a study (docs/api.md, "Canonical objects"): its staff create, rename, alias and
delete it, and its aliases map only that study's records. Objects with no study serve the records
imported without one: every researcher reads them, admins change them. Participants never read
objects (their aliases are the crowd's own words); the teleop page reads a study's wanted names.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status
from sqlalchemy import select, update

from backend.api import access, guards
from backend.api.deps import CurrentUser, ItemId, ResearcherUser, SessionDep, SettingsDep, get_or_404, is_staff
from backend.models import CanonicalObject, Grasp, ObjectModelRow, Study
from backend.schemas import Message, ObjectCreate, ObjectIn, ObjectOut, WantedOut
from backend.services import objects as object_service
from backend.services.errors import forbidden
from backend.services.wanted import wanted_objects

router = APIRouter(prefix="/objects", tags=["objects"])


def _changeable_object(db: SessionDep, user: CurrentUser, object_id: int) -> CanonicalObject:
    obj = guards.visible_object(db, user, object_id)
    if obj.study_id is None and not access.is_admin(user):
        raise forbidden(f"object {object_id} serves the records imported without a study: only an admin changes it")
    return obj


@router.get("", response_model=list[ObjectOut])
def list_objects(user: ResearcherUser, db: SessionDep,
                 study_id: Annotated[int | None, Query(ge=1, le=2_147_483_647,
                                                       description="Only this study's objects.")] = None,
                 ) -> list[CanonicalObject]:
    """The canonical objects of the caller's studies and those of no study, by name (staff only)."""
    if study_id is not None:
        access.require_study_access(db, user, study_id)
        return object_service.objects_of(db, study_id)
    return list(db.scalars(select(CanonicalObject).where(access.visible_study_clause(CanonicalObject.study_id, user))
                           .order_by(CanonicalObject.name, CanonicalObject.id)))


@router.post("", response_model=ObjectOut, status_code=status.HTTP_201_CREATED)
def create_object(body: ObjectCreate, user: ResearcherUser, db: SessionDep) -> CanonicalObject:
    """Add a canonical object to one of the caller's studies; that study's unmapped records labelled
    with its name or an alias are mapped to it. Without `study_id` (admins only) it serves the
    records imported without a study."""
    if body.study_id is None:
        access.require_global_scope(user, "an object")
    else:
        access.require_study_access(db, user, body.study_id)
    object_service.refuse_name_clash(db, body.study_id, body.name)
    obj = CanonicalObject(study_id=body.study_id, name=body.name, description=body.description,
                          aliases=sorted(set(body.aliases)))
    db.add(obj)
    db.flush()
    object_service.map_unmapped_records(db, obj)
    db.commit()
    return obj


@router.get("/{object_id}", response_model=ObjectOut)
def read_object(object_id: ItemId, user: ResearcherUser, db: SessionDep) -> CanonicalObject:
    """One canonical object (staff of its study)."""
    return guards.visible_object(db, user, object_id)


@router.put("/{object_id}", response_model=ObjectOut, dependencies=[guards.ObjectStaff])
def replace_object(object_id: ItemId, body: ObjectIn, user: ResearcherUser, db: SessionDep) -> CanonicalObject:
    """Rename an object or change its aliases (staff of its study); its study's newly matching unmapped
    records are mapped. Records already mapped keep their object."""
    obj = _changeable_object(db, user, object_id)
    object_service.refuse_name_clash(db, obj.study_id, body.name, keep=obj.id)
    obj.name, obj.description, obj.aliases = body.name, body.description, sorted(set(body.aliases))
    db.flush()
    object_service.map_unmapped_records(db, obj)
    db.commit()
    return obj


@router.delete("/{object_id}", response_model=Message)
def delete_object(object_id: ItemId, user: ResearcherUser, db: SessionDep) -> Message:
    """Delete an object (staff of its study): its records and models keep their crowd labels and become
    unmapped, ready to map onto another object."""
    obj = _changeable_object(db, user, object_id)
    unmapped = len(db.scalars(select(Grasp.id).where(Grasp.object_id == obj.id)).all())
    db.execute(update(Grasp).where(Grasp.object_id == obj.id).values(object_id=None)
               .execution_options(synchronize_session=False))
    db.execute(update(ObjectModelRow).where(ObjectModelRow.object_id == obj.id).values(object_id=None)
               .execution_options(synchronize_session=False))
    db.delete(obj)
    db.commit()
    return Message(detail=f"object {object_id} deleted; {unmapped} records keep their labels, unmapped")


wanted_router = APIRouter(tags=["objects"])


@wanted_router.get("/studies/{study_id}/wanted", response_model=list[WantedOut])
def study_wanted(study_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep) -> list[WantedOut]:
    """The objects this study's database needs most (fewest views so far), by name: a pickup of one
    earns `bonus_points` on top of the usual points. Empty until its staff define canonical objects.
    Participants read it for a study they take part in (a booking, a place in its queue or a
    session); staff for their own studies."""
    if is_staff(user):
        access.require_study_access(db, user, study_id)
    else:
        get_or_404(db, Study, study_id, "study")
        if not access.takes_part(db, user, study_id):
            raise forbidden(f"the wanted objects are shown to the participants of study {study_id}: join it first")
    return [WantedOut(**w.__dict__) for w in wanted_objects(db, study_id, settings)]
