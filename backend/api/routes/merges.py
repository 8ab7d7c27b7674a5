"""Candidate pairwise merges for researchers to judge, and the merge classifier retrained from the verdicts.

Every pair test of a model build is kept as a merge candidate. Researchers look at the two sides put
together (`cloud.ply`), judge them, and retrain the classifier from their verdicts in one call; the
new classifier is used by later builds once it is active.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response, status
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.api import access, guards
from backend.api.deps import BlobsDep, ItemId, ResearcherUser, SessionDep, get_or_404
from backend.api.responses import attachment
from backend.api.routes.perception import _enqueue
from backend.core.celery_app import QUEUE_BUILDS
from backend.models import Job, JobKind, MergeCandidate, MergeClassifierRow, User
from backend.schemas import (
    JobOut,
    MergeCandidateOut,
    MergeCandidatePage,
    MergeClassifierDetail,
    MergeClassifierList,
    MergeClassifierOut,
    MergeTrainingIn,
    VerdictIn,
)
from backend.services import merges
from backend.services.errors import ServiceError

router = APIRouter(tags=["merges"])

QueryId = Annotated[int | None, Query(ge=1, le=2_147_483_647)]
TRAIN_TASK = "worker.merge_tasks.train_merge_classifier"


# --- candidates ---------------------------------------------------------------------------------

def _candidate(db: Session, user: User, candidate_id: int) -> MergeCandidate:
    """The candidate, if its study is the caller's (or it has none): 404 unknown or another's."""
    candidate: MergeCandidate = get_or_404(db, MergeCandidate, candidate_id, "merge candidate")
    access.require_row_access(db, user, candidate.study_id, f"merge candidate {candidate_id}")
    return candidate


@router.get("/merges", response_model=MergeCandidatePage)
def list_merges(
    user: ResearcherUser,
    db: SessionDep,
    verdict: Annotated[merges.VerdictFilter | None, Query(
        description="`pending` (not judged), `merge`, `reject`, or `judged` (either).")] = None,
    label: Annotated[str | None, Query(max_length=200)] = None,
    job_id: QueryId = None,
    study_id: QueryId = None,
    registration: Annotated[merges.RegistrationKind | None, Query(
        description="`upright` (the pairs retraining learns from; includes candidates recorded before the kind "
                    "was stored) or `free` (six degrees of freedom).")] = None,
    order: Annotated[merges.CandidateOrder, Query(
        description="`uncertain`: P(success) closest to the classifier's threshold first; `newest`.")] = "uncertain",
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2_147_483_647)] = 0,
) -> MergeCandidatePage:
    """Candidate merges from model builds (researcher). By default those that most need a human come
    first: the classifier was least sure about them. `total` counts every match. Researchers see the
    candidates of their studies' builds and of global builds (no study); admins all."""
    items, total = merges.list_candidates(db, verdict=verdict, label=label, job_id=job_id, study_id=study_id,
                                          registration=registration, order=order, limit=limit, offset=offset,
                                          visible=access.visible_study_clause(MergeCandidate.study_id, user))
    return MergeCandidatePage(items=[MergeCandidateOut.model_validate(c) for c in items], total=total,
                              limit=limit, offset=offset)


@router.get("/merges/{candidate_id}", response_model=MergeCandidateOut)
def read_merge(candidate_id: ItemId, user: ResearcherUser, db: SessionDep) -> MergeCandidate:
    """One candidate merge: its views, registration, metrics, the classifier's decision and the verdict."""
    return _candidate(db, user, candidate_id)


@router.get("/merges/{candidate_id}/cloud.ply", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "PLY file"},
                       409: {"description": "A view's grasp or cloud is gone from the store"}})
def merge_cloud(candidate_id: ItemId, user: ResearcherUser, db: SessionDep, blobs: BlobsDep,
                tint: Annotated[bool, Query(description="Colour base points blue-ish, target points orange-ish.")] = False,
                ) -> Response:
    """The candidate merge to look at, as binary PLY: the base views and the registered target views
    put together in the base node's frame (metres), base points first; the `X-Base-Points` header
    says how many points are the base's."""
    from worker.perception.io import ply_bytes

    candidate = _candidate(db, user, candidate_id)
    cloud, base_points = merges.candidate_cloud(db, blobs, candidate, tint=tint)
    return Response(ply_bytes(cloud), media_type="application/octet-stream",
                    headers={"Content-Disposition": attachment(f"merge-{candidate.id}.ply"),
                             "X-Base-Points": str(base_points)})


@router.put("/merges/{candidate_id}/verdict", response_model=MergeCandidateOut, dependencies=[guards.CandidateStaff])
def judge_merge(candidate_id: ItemId, body: VerdictIn, user: ResearcherUser, db: SessionDep) -> MergeCandidate:
    """Judge a candidate (researcher): `merge: true` if both sides are the same object and the
    registration put them together correctly, else `false`. A verdict may be changed."""
    candidate = _candidate(db, user, candidate_id)
    merges.set_verdict(candidate, user, body.merge)
    db.commit()
    return candidate


@router.delete("/merges/{candidate_id}/verdict", response_model=MergeCandidateOut)
def clear_merge_verdict(candidate_id: ItemId, user: ResearcherUser, db: SessionDep) -> MergeCandidate:
    """Withdraw a verdict: the candidate is pending again and no longer trains the classifier."""
    candidate = _candidate(db, user, candidate_id)
    merges.clear_verdict(candidate)
    db.commit()
    return candidate


# --- classifiers --------------------------------------------------------------------------------

def _classifier(db: Session, user: User, classifier_id: int) -> MergeClassifierRow:
    """A trained classifier, if it was trained from the caller's study's verdicts (or every study's)."""
    row: MergeClassifierRow = get_or_404(db, MergeClassifierRow, classifier_id, "merge classifier")
    access.require_row_access(db, user, row.study_id, f"merge classifier {classifier_id}")
    return row


def _shipped(active: bool) -> MergeClassifierOut:
    doc = merges.default_document()
    cv = merges.clean_json(doc.get("cv", {}))
    n = int(cv.get("n") or len(doc.get("training_set", {}).get("y", [])))
    return MergeClassifierOut(id=None, source="shipped", version=None, active=active,
                              accept_threshold=float(doc["accept_threshold"]), cv=cv,
                              params=merges.clean_json(doc.get("params", {})), n_pairs=n, n_verdicts=0)


def _trained(row: MergeClassifierRow) -> MergeClassifierOut:
    return MergeClassifierOut(id=row.id, source="trained", version=row.version, active=row.active,
                              accept_threshold=row.accept_threshold, cv=merges.clean_json(row.cv),
                              params=merges.clean_json(row.params), n_pairs=row.n_pairs, n_verdicts=row.n_verdicts,
                              study_id=row.study_id, job_id=row.job_id, created_by=row.created_by,
                              created_at=row.created_at)


def _detail(summary: MergeClassifierOut, document: dict[str, Any], what: str) -> MergeClassifierDetail:
    model = merges.classifier_from_document(document, what)
    return MergeClassifierDetail(**summary.model_dump(), tree=model.describe(), rules=merges.tree_rules(model),
                                 depth=model.depth,
                                 provenance=merges.clean_json(document.get("provenance", {})))


@router.post("/merge-classifiers", response_model=JobOut, status_code=status.HTTP_202_ACCEPTED,
             responses={409: {"description": "No verdicts to train on"}})
def train_merge_classifier(body: MergeTrainingIn, request: Request, user: ResearcherUser, db: SessionDep) -> Job:
    """Retrain the merge classifier from researcher verdicts, in one call (researcher). The judged
    upright candidates in scope are added to the active classifier's training pairs (the shipped one's
    when none is active) and the tree is re-selected by cross-validation (folds split by object).
    Verdicts on six-degree-of-freedom candidates are left out and counted: the free tree decides
    those. Answers 202 with the job; its `result` says the cross-validated accuracy, fpr and tpr, the
    pairs and verdicts used, and whether the new classifier was activated (only if `activate` and its
    fpr ≤ `max_fpr`) or why not. Researchers retrain from one of their studies (`study_id`); over every
    study's verdicts (no `study_id`) is admin-only."""
    if body.study_id is not None:
        access.require_study_access(db, user, body.study_id)
    else:
        access.require_global_scope(user, "retraining the merge classifier")
    if merges.judged_count(db, body.study_id, registration="upright") == 0:
        scope = f" in study {body.study_id}" if body.study_id is not None else ""
        free = merges.judged_count(db, body.study_id, registration="free")
        why = (f" ({free} judged candidates were registered in six degrees of freedom: their views had no up "
               "direction, and those verdicts do not train the upright classifier)") if free else ""
        raise ServiceError(409, f"no judged merge candidates{scope}{why}: judge some upright ones with "
                                "PUT /merges/{id}/verdict before retraining")
    job = Job(kind=JobKind.merge_training, params=body.model_dump(), created_by=user.id)
    return _enqueue(request, db, job, TRAIN_TASK, QUEUE_BUILDS)


@router.get("/merge-classifiers", response_model=MergeClassifierList)
def list_merge_classifiers(user: ResearcherUser, db: SessionDep) -> MergeClassifierList:
    """The shipped classifier and every one trained here that the caller may see (from their studies'
    verdicts, or from every study's), newest first; `active` marks the one model builds use (the shipped
    one when no trained one is active)."""
    active_row = merges.active_classifier_row(db)
    active = active_row.id if active_row is not None else None
    rows = list(db.scalars(select(MergeClassifierRow).where(
        access.visible_study_clause(MergeClassifierRow.study_id, user)).order_by(MergeClassifierRow.id.desc())))
    return MergeClassifierList(active_id=active, default=_shipped(active is None), items=[_trained(r) for r in rows])


@router.get("/merge-classifiers/default", response_model=MergeClassifierDetail)
def read_default_merge_classifier(_: ResearcherUser, db: SessionDep) -> MergeClassifierDetail:
    """The shipped classifier for upright registrations, which decides grasp-record merges until a retrained
    one is activated (worker/merge_classifier.json): figures, settings and the tree as text."""
    active = merges.active_classifier_row(db) is None
    return _detail(_shipped(active), merges.default_document(), "the shipped merge classifier")


@router.post("/merge-classifiers/default/activate", response_model=MergeClassifierOut)
def activate_default_merge_classifier(_: ResearcherUser, db: SessionDep) -> MergeClassifierOut:
    """Go back to the shipped classifier: no trained one stays active (researcher)."""
    merges.activate(db, None)
    db.commit()
    return _shipped(True)


@router.get("/merge-classifiers/{classifier_id}", response_model=MergeClassifierDetail,
            responses={409: {"description": "Its stored file is missing or invalid"}})
def read_merge_classifier(classifier_id: ItemId, user: ResearcherUser, db: SessionDep, blobs: BlobsDep) -> MergeClassifierDetail:
    """A trained classifier: cross-validated figures, settings, provenance, the tree as text and its rules."""
    row = _classifier(db, user, classifier_id)
    return _detail(_trained(row), merges.classifier_document(blobs, row), f"merge classifier {row.id}")


@router.post("/merge-classifiers/{classifier_id}/activate", response_model=MergeClassifierOut,
             responses={409: {"description": "Its file is unusable, or its FPR is over its bound (without force)"}})
def activate_merge_classifier(
    classifier_id: ItemId, user: ResearcherUser, db: SessionDep, blobs: BlobsDep,
    force: Annotated[bool, Query(description="Activate even if its cross-validated FPR is over the bound it was trained for.")] = False,
) -> MergeClassifierOut:
    """Make a trained classifier the one later model builds use (researcher); the previous one is
    deactivated in the same transaction."""
    row = _classifier(db, user, classifier_id)
    merges.check_activatable(blobs, row, force)
    merges.activate(db, row)
    db.commit()
    return _trained(row)
