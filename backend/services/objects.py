"""Canonical objects, each in one scope: a study, or none (records imported without a study).

A crowd label only ever maps onto an object of its record's own scope, so one study's staff can
neither rename another study's objects nor pull its records onto theirs.
"""

from __future__ import annotations

from sqlalchemy import ColumnElement, select, update
from sqlalchemy.orm import Session

from backend.models import CanonicalObject, Grasp
from backend.services.errors import conflict


def in_scope(study_id: int | None) -> ColumnElement[bool]:
    """Objects of this study (or, for None, those with no study)."""
    column = CanonicalObject.study_id
    return column.is_(None) if study_id is None else column == study_id


def _records_in_scope(study_id: int | None) -> ColumnElement[bool]:
    return Grasp.study_id.is_(None) if study_id is None else Grasp.study_id == study_id


def objects_of(db: Session, study_id: int | None) -> list[CanonicalObject]:
    """The scope's objects, by name."""
    return list(db.scalars(select(CanonicalObject).where(in_scope(study_id)).order_by(CanonicalObject.name)))


def named(db: Session, study_id: int | None, name: str) -> CanonicalObject | None:
    return db.scalar(select(CanonicalObject).where(in_scope(study_id), CanonicalObject.name == name))


def refuse_name_clash(db: Session, study_id: int | None, name: str, keep: int | None = None) -> None:
    """409 when another object of the scope has this name (``keep``: the object being renamed)."""
    clash = named(db, study_id, name)
    if clash is not None and clash.id != keep:
        where = f"study {study_id}" if study_id is not None else "the records without a study"
        raise conflict(f"{where} already has an object named {name!r} (object {clash.id})")


def object_for_label(db: Session, study_id: int | None, label: str | None) -> int | None:
    """The scope's object whose name or alias is this crowd label (case-insensitive), if any."""
    if not label:
        return None
    wanted = label.strip().lower()
    for obj in objects_of(db, study_id):
        if obj.name.lower() == wanted or wanted in (a.lower() for a in obj.aliases or []):
            return obj.id
    return None


def map_unmapped_records(db: Session, obj: CanonicalObject) -> int:
    """Map the scope's still-unmapped records labelled with the object's name or an alias onto it."""
    names = {obj.name.lower(), *(a.lower() for a in obj.aliases)}
    rows = db.execute(select(Grasp.id, Grasp.raw_label).where(
        _records_in_scope(obj.study_id), Grasp.object_id.is_(None), Grasp.raw_label.is_not(None)))
    ids = [gid for gid, label in rows if label is not None and label.strip().lower() in names]
    if ids:
        db.execute(update(Grasp).where(Grasp.id.in_(ids)).values(object_id=obj.id).execution_options(
            synchronize_session=False))
    return len(ids)
