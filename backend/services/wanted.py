"""Which objects the database needs most: participants get bonus points for picking those.

An object is wanted when, among the canonical objects, it has the fewest successful views in the
study so far (at most ``wanted_objects_max`` of them, and only those below the best-covered object).
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.core.config import Settings
from backend.models import CanonicalObject, Grasp


@dataclass(frozen=True)
class WantedObject:
    object_id: int
    name: str
    views: int
    bonus_points: int


def view_counts(db: Session, study_id: int, exclude_grasp_id: int | None = None) -> dict[int, int]:
    query = select(Grasp.object_id, func.count()).where(
        Grasp.study_id == study_id, Grasp.success.is_(True), Grasp.object_id.is_not(None)).group_by(Grasp.object_id)
    if exclude_grasp_id is not None:
        query = query.where(Grasp.id != exclude_grasp_id)
    return {object_id: count for object_id, count in db.execute(query).all() if object_id is not None}


def wanted_objects(db: Session, study_id: int, settings: Settings, exclude_grasp_id: int | None = None) -> list[WantedObject]:
    objects = list(db.scalars(select(CanonicalObject).where(CanonicalObject.study_id == study_id)
                              .order_by(CanonicalObject.name)))
    if not objects:
        return []
    counts = view_counts(db, study_id, exclude_grasp_id)
    ranked = sorted(objects, key=lambda o: (counts.get(o.id, 0), o.name))
    most = max(counts.get(o.id, 0) for o in objects)
    chosen = [o for o in ranked if counts.get(o.id, 0) < most or most == 0][: settings.wanted_objects_max]
    return [WantedObject(o.id, o.name, counts.get(o.id, 0), settings.points_wanted_bonus) for o in chosen]


def award_bonus(db: Session, grasp: Grasp, settings: Settings) -> None:
    """Give the bonus once, if the grasp's object was wanted before this grasp counted."""
    if grasp.bonus_points or grasp.object_id is None or grasp.study_id is None or not grasp.success:
        return
    wanted = {w.object_id for w in wanted_objects(db, grasp.study_id, settings, exclude_grasp_id=grasp.id)}
    if grasp.object_id in wanted:
        grasp.bonus_points = settings.points_wanted_bonus
