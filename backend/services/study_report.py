"""A study's report: who took part, how the sessions went, what the grasps achieved, how much the crowd's
labels agree before and after curation, the models per object and the latest recognition evaluation.

Everything comes from the study's rows in a fixed number of queries (sessions, a grasp aggregate, the labels
grouped by text, curation's per-object agreement, the models grouped by object, the latest evaluation job
and, when it has no accuracy, the latest refused one),
never one query per row, so a report of a study with thousands of records costs what a small one does.

Definitions (they are the API's, see :class:`backend.schemas.StudyReportOut`):

- A session is *running* while live and inside its time; *completed* when it ran its full time (ended at
  its end time, or is live past it and about to be ended) or had no time limit and the participant ended
  it; *ended early* when the participant or a researcher ended it before its time. Its hours run from its
  start to its end (a running one: to now).
- Grasps per hour: the records made in the study's sessions over the sessions' hours.
- Label agreement is measured per canonical object, over the study's labelled records that curation placed
  on one (the object is taken as what the record is of; records on no object are in neither figure):
  ``agreement_before`` is the share whose text, exactly as typed (surrounding spaces aside), is the most
  common text among their object's records; ``agreement_after`` the share whose label as curation reads
  it (case, punctuation and plurals aside) is the most common one, the record-weighted mean of the
  per-object ``agreement`` of :func:`backend.services.curation.agreement`.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.core.db import utcnow
from backend.models import Grasp, Job, JobKind, JobStatus, ObjectModelRow, RobotSession, SessionStatus, Study
from backend.services import curation

log = logging.getLogger(__name__)

SECONDS_PER_HOUR = 3600.0


def ratio(part: float, whole: float) -> float | None:
    """``part / whole``, or None when there is nothing to divide by."""
    return part / whole if whole else None


# --- sessions ------------------------------------------------------------------------------------

@dataclass
class SessionFigures:
    total: int = 0
    completed: int = 0
    ended_early: int = 0
    running: int = 0
    hours: float = 0.0


def session_outcome(status: SessionStatus, ends_at: datetime | None, ended_at: datetime | None,
                    end_reason: str | None, now: datetime) -> str:
    """``running``, ``completed`` or ``ended_early`` (see the module's definitions)."""
    if status == SessionStatus.live:
        return "completed" if ends_at is not None and ends_at <= now else "running"
    reason = end_reason or ""
    if reason.startswith("time_up") or (ends_at is not None and ended_at is not None and ended_at >= ends_at):
        return "completed"
    if ends_at is None and reason.startswith("ended_by_participant"):
        return "completed"  # an unlimited session ends when its participant is done
    return "ended_early"


def session_seconds(status: SessionStatus, started_at: datetime, ends_at: datetime | None,
                    ended_at: datetime | None, now: datetime) -> float:
    """How long the session ran: to its end, or (live) to now but never past its end time."""
    if status == SessionStatus.live or ended_at is None:
        end = now if ends_at is None else min(now, ends_at)
    else:
        end = ended_at
    return max(0.0, (end - started_at).total_seconds())


def session_figures(db: Session, study_id: int, now: datetime) -> tuple[SessionFigures, int]:
    """The sessions' counts by outcome and their hours, and the distinct participants (one query)."""
    figures = SessionFigures()
    users: set[int] = set()
    seconds = 0.0
    for user_id, status, started_at, ends_at, ended_at, end_reason in db.execute(select(
            RobotSession.user_id, RobotSession.status, RobotSession.started_at, RobotSession.ends_at,
            RobotSession.ended_at, RobotSession.end_reason).where(RobotSession.study_id == study_id)):
        users.add(user_id)
        figures.total += 1
        outcome = session_outcome(status, ends_at, ended_at, end_reason, now)
        setattr(figures, outcome, getattr(figures, outcome) + 1)
        seconds += session_seconds(status, started_at, ends_at, ended_at, now)
    figures.hours = seconds / SECONDS_PER_HOUR
    return figures, len(users)


# --- grasps --------------------------------------------------------------------------------------

def grasp_figures(db: Session, study_id: int, hours: float) -> dict[str, Any]:
    """Records, successes and placements of the study's records (one aggregate query)."""
    total, in_sessions, successes, attempts, hits = db.execute(select(
        func.count(),
        func.count().filter(Grasp.session_id.is_not(None)),
        func.count().filter(Grasp.success.is_(True)),
        func.count().filter(Grasp.placement_hit.is_not(None)),
        func.count().filter(Grasp.placement_hit.is_(True))).where(Grasp.study_id == study_id)).one()
    return {"total": total, "in_sessions": in_sessions, "successes": successes,
            "per_hour": in_sessions / hours if hours > 0 else None,
            "success_rate": ratio(successes, total),
            "placement_attempts": attempts, "placement_hits": hits, "placement_hit_rate": ratio(hits, attempts)}


# --- labels, objects, models ---------------------------------------------------------------------

def label_counts(db: Session, study_id: int) -> Counter[str]:
    """Records per label text (surrounding spaces aside); records without a label under ``""`` (one query,
    a row per distinct text)."""
    counts: Counter[str] = Counter()
    for label, n in db.execute(select(Grasp.raw_label, func.count()).where(Grasp.study_id == study_id)
                               .group_by(Grasp.raw_label)):
        counts[(label or "").strip()] += n
    return counts


def models_by_object(db: Session, study_id: int) -> tuple[Counter[int], int, int]:
    """The study's active models per canonical object, all its active models, and the distinct labels
    (one per object class) they model (one query)."""
    per_object: Counter[int] = Counter()
    labels: set[str] = set()
    total = 0
    for object_id, label, n in db.execute(select(ObjectModelRow.object_id, ObjectModelRow.label, func.count()).where(
            ObjectModelRow.study_id == study_id, ObjectModelRow.active.is_(True)).group_by(
            ObjectModelRow.object_id, ObjectModelRow.label)):
        total += n
        labels.add(label)
        if object_id is not None:
            per_object[object_id] += n
    return per_object, total, len(labels)


def label_figures(db: Session, study_id: int, models: Counter[int]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The labels' counts and agreement before and after curation, and the per-object rows (``models``:
    active models per object)."""
    counts = label_counts(db, study_id)
    unlabelled = counts.pop("", 0)
    per_object = curation.agreement(db, study_id)
    labelled_on_objects = raw_agreeing = normalised_agreeing = 0.0
    objects = []
    for row in per_object:
        written = sum(n for _, n in row.labels)
        if written:
            labelled_on_objects += written
            raw_agreeing += row.labels[0][1]  # curation lists the texts most used first
            normalised_agreeing += (row.agreement or 0.0) * written
        objects.append({"object_id": row.object_id, "name": row.name, "records": row.records,
                        "labelled_records": written, "distinct_labels": len(row.labels),
                        "top_label": row.labels[0][0] if row.labels else None,
                        "models": models.get(row.object_id, 0), "agreement_before": ratio(row.labels[0][1], written)
                        if written else None, "agreement": row.agreement})
    labels = {"labelled_records": sum(counts.values()), "unlabelled_records": unlabelled,
              "distinct_raw_labels": len(counts), "objects": len(per_object),
              "records_on_objects": sum(row.records for row in per_object),
              "labelled_records_on_objects": int(labelled_on_objects),
              "agreement_before": ratio(raw_agreeing, labelled_on_objects),
              "agreement_after": ratio(normalised_agreeing, labelled_on_objects)}
    return labels, objects


# --- evaluation ----------------------------------------------------------------------------------

def _finished(job: Job) -> datetime:
    return job.finished_at or job.created_at


def test_views_of(result: dict[str, Any]) -> int | None:
    """How many test views the evaluation recognised: its ``test_views``, else the sum over its iterations,
    else its confusion matrix's total (results written before evaluations counted them); None: unknown."""
    if isinstance(result.get("test_views"), int):
        return int(result["test_views"])
    iterations = result.get("iterations")
    if isinstance(iterations, list) and iterations and all(isinstance(it, dict) and "test_views" in it for it in iterations):
        return sum(int(it["test_views"]) for it in iterations)
    matrix = (result.get("confusion") or {}).get("matrix")
    if isinstance(matrix, list) and matrix:
        return sum(int(n) for row in matrix for n in row)
    return None


def left_out_of(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The objects the evaluation left out, in the report's shape (the worker writes ``views``)."""
    out = []
    for o in result.get("left_out") or []:
        if isinstance(o, dict) and "object" in o:
            records = int(o.get("views", o.get("records", 0)) or 0)
            out.append({"object": str(o["object"]), "records": records, "needed": int(o.get("needed") or 0),
                        "reason": str(o.get("reason") or "")})
    return out


def no_accuracy_reason(job: Job, test_views: int | None) -> str | None:
    """Why the evaluation has no accuracy to report (None: it has one)."""
    result = job.result or {}
    if job.status == JobStatus.failed:
        return f"evaluation #{job.id} was refused: {result.get('refused') or job.error}"
    if test_views == 0:
        return (f"evaluation #{job.id} recognised no test view, so it has no accuracy: every object needs at "
                "least 2 labelled records of successful pickups (one to train on, one to test); run it again "
                "once the objects have them")
    return None


def _latest_evaluation_job(db: Session, study_id: int, *where: Any) -> Job | None:
    return db.scalars(select(Job).where(Job.kind == JobKind.evaluation, Job.params["study_id"].as_integer() == study_id,
                                        *where).order_by(Job.finished_at.desc(), Job.id.desc()).limit(1)).first()


def latest_evaluation(db: Session, study_id: int) -> dict[str, Any] | None:
    """The study's latest succeeded evaluation with an accuracy, else its latest one without (refused for too
    few records, or an old one that recognised no test view), in the report's shape (one or two queries);
    None without any. An evaluation without a test view reports no accuracy, only why."""
    job = _latest_evaluation_job(db, study_id, Job.status == JobStatus.succeeded)
    if job is None or no_accuracy_reason(job, test_views_of(job.result or {})):
        refused = _latest_evaluation_job(db, study_id, Job.status == JobStatus.failed,
                                         Job.result["refused"].as_string().is_not(None))
        if refused is not None and (job is None or _finished(refused) >= _finished(job)):
            job = refused
    if job is None:
        return None
    result = job.result or {}
    confusion = result.get("confusion") or {}
    labels = [str(label) for label in confusion.get("labels") or []]
    iterations = result.get("iterations")
    test_views = test_views_of(result)
    reason = no_accuracy_reason(job, test_views)
    return {
        "job_id": job.id, "finished_at": job.finished_at,
        "accuracy_mean": None if reason else float(result.get("accuracy_mean") or 0.0),
        "accuracy_std": None if reason else float(result.get("accuracy_std") or 0.0),
        "no_accuracy_reason": reason,
        "test_views": test_views,
        "left_out": left_out_of(result),
        "iterations": len(iterations) if isinstance(iterations, list) else int(iterations or 0),
        "models_per_object": result.get("models_per_object") if isinstance(result.get("models_per_object"),
                                                                             (int, float)) else None,
        "confusion": {"labels": labels, "predicted": [str(p) for p in confusion.get("predicted") or labels],
                      "matrix": [[int(n) for n in row] for row in confusion.get("matrix") or []]},
    }


# --- the report ----------------------------------------------------------------------------------

def study_report(db: Session, study: Study, now: datetime | None = None) -> dict[str, Any]:
    """The study's report as :class:`backend.schemas.StudyReportOut` reads it."""
    now = now or utcnow()
    sessions, participants = session_figures(db, study.id, now)
    per_object_models, models, modelled_objects = models_by_object(db, study.id)
    labels, objects = label_figures(db, study.id, per_object_models)
    grasps = grasp_figures(db, study.id, sessions.hours)
    report: dict[str, Any] = {
        "study_id": study.id, "study_name": study.name, "generated_at": now,
        "participants": participants,
        "sessions": sessions.__dict__,
        "grasps": grasps,
        "labels": labels,
        "objects": objects,
        "models": models,
        "models_per_object": ratio(models, modelled_objects),
        "evaluation": latest_evaluation(db, study.id),
    }
    log.info("study %d report: %d sessions, %d records, %d objects, %d models", study.id, sessions.total,
             grasps["total"], labels["objects"], models)
    return report
