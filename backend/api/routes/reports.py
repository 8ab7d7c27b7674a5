"""Study reports (the study's staff): a study's figures from first session to recognition accuracy."""

from __future__ import annotations

from fastapi import APIRouter

from backend.api import access
from backend.api.deps import ItemId, ResearcherUser, SessionDep
from backend.schemas import StudyReportOut
from backend.services.study_report import study_report

router = APIRouter(tags=["reports"])


@router.get("/studies/{study_id}/report", response_model=StudyReportOut)
def read_study_report(study_id: ItemId, user: ResearcherUser, db: SessionDep) -> StudyReportOut:
    """The study in figures: participants; sessions (completed, ended early, running) and their hours; grasp
    records, records per session hour, the pickup success rate and placement hits; the labels and their
    agreement before and after curation; per canonical object its records, models and agreement; models per
    object; and the latest succeeded evaluation with its confusion matrix (without one, the latest evaluation
    that has no accuracy, with `no_accuracy_reason` saying why: refused for too few records, or no test view).
    A study with no data yet answers zeros and nulls. Rates are fractions in [0, 1].

    Label agreement is measured per canonical object, over the labelled records curation mapped onto one
    (records on no object are in neither figure): `agreement_before` (raw text) is the share whose text,
    exactly as typed, is the most common text among their object's records; `agreement_after` (curated
    objects) the share whose label, case, punctuation and plurals aside, is their object's most common one.

    The study's owner, members and admins; 404 unknown or someone else's study, 403 a participant."""
    study = access.require_study_access(db, user, study_id)
    return StudyReportOut.model_validate(study_report(db, study))
