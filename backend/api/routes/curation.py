"""Label curation (the study's staff): the crowd's labels with suggestions, bulk assignment onto
canonical objects, and how much the labellers agree per object."""

from __future__ import annotations

from fastapi import APIRouter

from backend.api import access, guards
from backend.api.deps import ItemId, ResearcherUser, SessionDep
from backend.schemas import (
    LabelAssignIn,
    LabelAssignOut,
    LabelCount,
    LabelGroupOut,
    LabelSuggestion,
    ObjectAgreementOut,
    ObjectOut,
)
from backend.services import curation

router = APIRouter(tags=["curation"])


@router.get("/studies/{study_id}/labels", response_model=list[LabelGroupOut])
def study_labels(study_id: ItemId, user: ResearcherUser, db: SessionDep) -> list[LabelGroupOut]:
    """Every distinct crowd label of the study, most records first, with the object most of its records
    map to and suggestions: `spelling` (case, plurals, punctuation, typos) against the canonical objects'
    names and aliases and against the study's more used labels; `clouds` (its records merged into one
    built model with another label's records)."""
    access.require_study_access(db, user, study_id)
    return [LabelGroupOut(raw_label=g.raw_label, records=g.records, object_id=g.object_id, object_name=g.object_name,
                          suggestions=[LabelSuggestion(**s.__dict__) for s in g.suggestions])
            for g in curation.label_groups(db, study_id)]


@router.post("/studies/{study_id}/labels/assign", response_model=LabelAssignOut, dependencies=[guards.StudyStaff])
def assign_labels(study_id: ItemId, body: LabelAssignIn, user: ResearcherUser, db: SessionDep) -> LabelAssignOut:
    """Map every record of the study carrying one of `raw_labels` onto an object (`object_id`, or a new
    one named `new_object_name`), in one transaction; the labels join the object's aliases, so later
    uploads with them are mapped by themselves. 422 a label no record of the study carries (nothing
    changed), 404 unknown object, 409 `new_object_name` taken."""
    access.require_study_access(db, user, study_id)
    updated, obj = curation.assign_labels(db, study_id, body.raw_labels, body.object_id, body.new_object_name)
    db.commit()
    return LabelAssignOut(updated=updated, object=ObjectOut.model_validate(obj))


@router.get("/studies/{study_id}/objects/agreement", response_model=list[ObjectAgreementOut])
def object_agreement(study_id: ItemId, user: ResearcherUser, db: SessionDep) -> list[ObjectAgreementOut]:
    """Per canonical object with records in the study: how many, the labels they carry, and the share
    whose normalised label is the most common one (labeller agreement)."""
    access.require_study_access(db, user, study_id)
    return [ObjectAgreementOut(object_id=a.object_id, name=a.name, records=a.records, agreement=a.agreement,
                               labels=[LabelCount(raw_label=label, count=n) for label, n in a.labels])
            for a in curation.agreement(db, study_id)]
