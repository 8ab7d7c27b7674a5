"""Study exports: session logs as CSV (RMS's log export) and the grasp dataset as a zip."""

from __future__ import annotations

import csv
import io

from fastapi import APIRouter, Response
from sqlalchemy import select

from backend.api import access
from backend.api.deps import BlobsDep, ItemId, ResearcherUser, SessionDep
from backend.api.responses import attachment
from backend.core.csv_safety import guard_row
from backend.models import Condition, RobotSession, SessionLog
from backend.services import datasets

router = APIRouter(tags=["exports"])

COLUMNS = ["study_id", "session_id", "user_id", "condition", "interface", "robot_id", "session_started_at",
           "session_ended_at", "end_reason", "log_id", "log_time", "log_type", "log_label", "log_entry"]


@router.get("/studies/{study_id}/export.csv", response_class=Response,
            responses={200: {"content": {"text/csv": {}}, "description": "One row per log entry"}})
def export_logs(study_id: ItemId, user: ResearcherUser, db: SessionDep) -> Response:
    """Every session of the study with its log entries, one row per entry (a session without entries gets
    one row with empty log columns). The study's owner, members and admins."""
    study = access.require_study_access(db, user, study_id)
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(COLUMNS)
    conditions = {c.id: c for c in db.scalars(select(Condition).where(Condition.study_id == study.id))}
    for session in db.scalars(select(RobotSession).where(RobotSession.study_id == study.id).order_by(RobotSession.id)):
        condition = conditions.get(session.condition_id)
        head = [study.id, session.id, session.user_id, condition.name if condition else "",
                condition.interface if condition else "", session.robot_id, session.started_at.isoformat(),
                session.ended_at.isoformat() if session.ended_at else "", session.end_reason or ""]
        logs = list(db.scalars(select(SessionLog).where(SessionLog.session_id == session.id).order_by(SessionLog.id)))
        if not logs:
            writer.writerow(guard_row(head + [""] * 5))
        for entry in logs:
            # labels and entries are what participants and robots typed: no cell may run as a formula
            writer.writerow(guard_row(head + [entry.id, entry.created_at.isoformat(), entry.type.value, entry.label,
                                              entry.entry]))
    return Response(out.getvalue(), media_type="text/csv",
                    headers={"Content-Disposition": attachment(f"study-{study.id}-logs.csv")})


@router.get("/studies/{study_id}/dataset.zip", response_class=Response,
            responses={200: {"content": {"application/zip": {}}, "description": "The dataset folder, zipped"}})
def export_dataset(study_id: ItemId, user: ResearcherUser, db: SessionDep, blobs: BlobsDep) -> Response:
    """The study's labelled, successful grasps in the dataset folder format (manifest.csv with
    cloud,label,… and PCD clouds), as a zip. The study's owner, members and admins."""
    access.require_study_access(db, user, study_id)
    data = datasets.export_zip(db, blobs, study_id)
    return Response(data, media_type="application/zip",
                    headers={"Content-Disposition": attachment(f"study-{study_id}-dataset.zip")})
