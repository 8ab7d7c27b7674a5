"""Celery task and helpers for the merge classifier retrained from researcher verdicts.

The backend enqueues ``worker.merge_tasks.train_merge_classifier`` by name (``POST
/api/v1/merge-classifiers``); model builds call :func:`load_active_classifier` for the classifier
to decide merges with. Trained classifiers are JSON files (``MergeClassifier.to_dict``) in the blob
store, one ``merge_classifiers`` row each; at most one is active.

**Candidate merges without unbounded growth.** A build tests every pair of a label's views, so a
30 × 10 build tests ≈ 2100 pairs, nearly all of them clear rejections no verdict would change.
:func:`review_selection` keeps, of a build's pair tests, what a researcher can judge with profit:
every merge the build made (what the models are made of; a wrong one is the costly error), the
uncertain ones (P(success) within :data:`UNCERTAIN_BAND` of the threshold, where a verdict moves
the tree) and a seeded :data:`SAMPLE_FRACTION` of the rest (so the clear decisions are still
audited). :func:`prune_candidates` then bounds what stays unjudged: per label at most
:data:`MAX_UNJUDGED_PER_LABEL` candidates, the least certain and newest kept. Judged candidates
are never pruned (they are training data).

Self-contained (it shares no helpers with ``worker.tasks``), so the two task modules can change
independently; the job-row handling follows the same rules: running → succeeded in one transaction
with the results, a transient fault retries the task, any other failure is recorded on the job.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from typing import Any

from celery import Task
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from backend.core.blobstore import BlobStore
from backend.core.celery_app import get_celery
from backend.core.config import Settings, get_settings
from backend.core.db import session_scope, utcnow
from backend.models import JobStatus, MergeCandidate, MergeClassifierRow
from backend.services import merges
from backend.services.errors import ServiceError
from worker.jobs import TRANSIENT, JobProgress, job_row, jsonable, run_job
from worker.perception.classifier import MergeClassifier, load_default, retrain

log = logging.getLogger(__name__)
app = get_celery()

DEFAULT_MAX_FPR = 0.03
#: A decision is uncertain when its P(success) lies this close to its threshold (the tree's leaves
#: there mix good and bad merges; a verdict on them is what retraining learns from).
UNCERTAIN_BAND = 0.2
#: The share of the other (clear) decisions kept as an audit sample.
SAMPLE_FRACTION = 0.05
#: The most unjudged candidates a label keeps across builds; older, more certain ones go first.
MAX_UNJUDGED_PER_LABEL = 60


def _uncertainty(p_success: float | None, threshold: float | None) -> float:
    """Distance of a decision's P(success) from its threshold (inf when either is unknown)."""
    if p_success is None or threshold is None or not math.isfinite(p_success) or not math.isfinite(threshold):
        return math.inf
    return abs(p_success - threshold)


def _sampled(decision: dict, fraction: float, seed: int) -> bool:
    """A draw that depends only on the pair (its views) and ``seed``: rebuilding the same views keeps
    the same sample, so repeated builds do not sample new rows each time."""
    views = sorted(str(v.get("view_id")) for side in ("base_views", "target_views") for v in decision.get(side) or [])
    digest = hashlib.sha256(f"{seed}:{'|'.join(views)}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2 ** 64 < fraction


def review_selection(decisions: list[dict], band: float = UNCERTAIN_BAND, sample_fraction: float = SAMPLE_FRACTION,
                     seed: int = 0) -> list[dict]:
    """The pair decisions of a build worth a researcher's verdict, in build order: the merges made
    (``merged``, every accepted one when the key is absent), the uncertain ones (within ``band`` of
    the threshold) and a seeded ``sample_fraction`` of the rest."""
    kept = []
    for d in decisions:
        merged = bool(d.get("merged", d.get("accepted", False)))
        uncertain = _uncertainty(d.get("p_success"), d.get("accept_threshold")) <= band
        if merged or uncertain or _sampled(d, sample_fraction, seed):
            kept.append(d)
    return kept


def prune_candidates(db: Session, labels: set[str] | None = None,
                     max_unjudged: int = MAX_UNJUDGED_PER_LABEL) -> int:
    """Delete unjudged candidates beyond ``max_unjudged`` per label (of ``labels``; None: all), keeping
    the accepted ones first, then the least certain, then the newest. Judged ones are never deleted.
    Returns how many rows were deleted (the caller commits)."""
    query = select(MergeCandidate.id, MergeCandidate.label, MergeCandidate.accepted, MergeCandidate.p_success,
                   MergeCandidate.accept_threshold).where(MergeCandidate.verdict.is_(None))
    if labels is not None:
        query = query.where(MergeCandidate.label.in_(sorted(labels)))
    by_label: dict[str, list[tuple[bool, float, int]]] = {}
    for cid, label, accepted, p, threshold in db.execute(query):
        by_label.setdefault(label, []).append((not accepted, _uncertainty(p, threshold), -cid))
    doomed = []
    for rows in by_label.values():
        rows.sort()
        doomed += [-neg_id for _, _, neg_id in rows[max_unjudged:]]
    for start in range(0, len(doomed), 500):  # bounded IN lists
        db.execute(delete(MergeCandidate).where(MergeCandidate.id.in_(doomed[start:start + 500])))
    if doomed:
        log.info("pruned %d unjudged merge candidates (at most %d per label kept)", len(doomed), max_unjudged)
    return len(doomed)


def load_active_classifier(db: Session, blobs: BlobStore) -> tuple[MergeClassifier, int | None]:
    """The researcher-activated merge classifier and its row id, or ``(load_default(), None)`` when
    none is active. An active classifier whose file is missing or invalid is logged and the shipped
    one used instead (with id None, so candidates recorded with it say so truthfully)."""
    row = merges.active_classifier_row(db)
    if row is None:
        return load_default(), None
    try:
        return merges.load_classifier(blobs, row), row.id
    except ServiceError as exc:
        log.error("the active merge classifier is unusable, using the shipped one: %s", exc.detail)
        return load_default(), None


def _carried_pairs(base: MergeClassifier, scope_ids: set[int]) -> tuple[MergeClassifier, int, list[int]]:
    """``base`` with the training rows it got from verdicts on candidates now in scope removed: the
    current verdicts replace them, so each verdict counts once and a changed or withdrawn verdict
    really changes the training set. Rows from verdicts outside the scope are carried over.

    Returns the trimmed classifier, how many of its rows are original (not verdicts, e.g. the
    shipped tuning pairs) and the candidate ids of the carried verdict rows, in row order."""
    ts = base.training_set or {}
    x, y = list(ts.get("x", [])), list(ts.get("y", []))
    original = min(int(base.provenance.get("base_pairs", len(y))), len(y))
    verdict_ids = [int(c) for c in base.provenance.get("verdict_candidate_ids", [])]
    if len(verdict_ids) != len(y) - original:  # provenance we cannot line up: keep every row
        log.warning("merge classifier provenance lists %d verdicts for %d verdict rows; keeping all rows",
                    len(verdict_ids), len(y) - original)
        return base, len(y), []
    keep = list(range(original)) + [original + k for k, c in enumerate(verdict_ids) if c not in scope_ids]
    carried = [c for c in verdict_ids if c not in scope_ids]
    if len(keep) == len(y):
        return base, original, carried
    trimmed = MergeClassifier.from_dict(base.to_dict())
    trimmed.training_set = {**ts, "x": [x[i] for i in keep], "y": [y[i] for i in keep]}
    if isinstance(ts.get("groups"), list) and len(ts["groups"]) == len(y):
        trimmed.training_set["groups"] = [ts["groups"][i] for i in keep]
    return trimmed, original, carried


def run_training(job_id: int, params: dict[str, Any], settings: Settings, progress: JobProgress) -> dict[str, Any]:
    """Retrain the merge classifier for a running job and store it; activate it when asked and its
    cross-validated false-positive rate is within ``max_fpr``. ``params``: ``study_id`` (None: every
    verdict), ``max_fpr`` (default 0.03), ``activate`` (default true)."""
    url = settings.sqlalchemy_url
    blobs = BlobStore(settings.blob_root)
    study_id = params.get("study_id")
    max_fpr = float(params.get("max_fpr", DEFAULT_MAX_FPR))
    want_active = bool(params.get("activate", True))
    with session_scope(url) as db:
        rows = merges.training_rows(db, study_id, registration="upright")
        scope_ids = merges.candidate_ids(db, study_id)
        base, base_id = load_active_classifier(db, blobs)
    ids = rows.ids
    if not ids:
        scope = f" in study {study_id}" if study_id is not None else ""
        other = (f" ({rows.other_registration} judged candidates were registered in six degrees of freedom, "
                 "which the shipped free tree decides; they do not train the upright one)") if rows.other_registration else ""
        raise ValueError(f"no judged upright merge candidates{scope} to train on{other}")
    base, original, carried = _carried_pairs(base, scope_ids)
    progress(0.1, f"retraining on {original} base pairs, {len(carried)} earlier verdicts and {len(ids)} verdicts",
             force=True)
    # folds split by object (each verdict's label) when the base pairs carry their objects too
    model = retrain(base, rows.x, rows.y, groups_new=rows.labels, max_fpr=max_fpr)
    model.provenance = jsonable({
        **model.provenance, "source": "researcher verdicts", "job_id": job_id, "study_id": study_id,
        "base_classifier_id": base_id, "base_source": base.provenance.get("base_source", base.provenance.get("source")),
        "base_pairs": original, "verdicts": len(carried) + len(ids), "carried_verdicts": len(carried),
        "verdict_candidate_ids": carried + ids})
    cv = jsonable(model.cv)
    allowed = float(cv["fpr"]) <= max_fpr
    activated = want_active and allowed
    if activated:
        reason = None
    elif not want_active:
        reason = "not asked to activate (activate=false); activate it with POST /merge-classifiers/{id}/activate"
    else:
        reason = (f"its cross-validated false-positive rate {cv['fpr']:.3f} is above max_fpr {max_fpr:.3f}; "
                  "the active classifier is unchanged")
    progress(0.9, "storing the classifier", force=True)
    digest = blobs.put(json.dumps(jsonable(model.to_dict())).encode())
    with session_scope(url) as db:
        row = MergeClassifierRow(blob_sha256=digest, version=merges.next_version(db),
                                 accept_threshold=float(model.accept_threshold), cv=cv,
                                 params=jsonable(model.params), n_pairs=int(cv["n"]),
                                 n_verdicts=len(carried) + len(ids),
                                 study_id=study_id, active=False, job_id=job_id)
        job = job_row(db, job_id)
        row.created_by = job.created_by
        db.add(row)
        db.flush()
        if activated:
            merges.activate(db, row)
        result = {"classifier_id": row.id, "version": row.version, "accuracy": cv["accuracy"], "fpr": cv["fpr"],
                  "tpr": cv["tpr"], "cv": cv, "n_pairs": row.n_pairs, "n_verdicts": row.n_verdicts,
                  "new_verdicts": len(ids), "carried_verdicts": len(carried),
                  "free_registration_verdicts": rows.other_registration, "max_fpr": max_fpr,
                  "activated": activated, "not_activated_because": reason, "base_classifier_id": base_id,
                  "depth": model.depth}
        job.status, job.progress, job.finished_at, job.result = JobStatus.succeeded, 1.0, utcnow(), result
        job.message = (f"classifier v{row.version}: cv accuracy {cv['accuracy']:.3f}, fpr {cv['fpr']:.3f} on "
                       f"{row.n_pairs} pairs ({row.n_verdicts} verdicts); " + ("activated" if activated else "not activated"))
    progress(1.0, job.message, force=True)
    log.info("merge training job %d: %s", job_id, job.message)
    return {"job_id": job_id, "status": "succeeded", **result}


@app.task(bind=True, name="worker.merge_tasks.train_merge_classifier", acks_late=True, autoretry_for=TRANSIENT,
          retry_backoff=True, retry_backoff_max=60, max_retries=3)
def train_merge_classifier(self: Task, job_id: int) -> dict[str, Any]:
    """Retrain the merge classifier from the judged candidates in the job's scope (see :func:`run_training`)."""
    settings = get_settings()
    return run_job(job_id, settings, lambda params: run_training(
        job_id, params, settings, JobProgress(self, job_id, settings.sqlalchemy_url)))
