"""What every worker task shares: job rows started, failed and advanced, results made JSON."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from celery import Task
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from backend.core.config import Settings
from backend.core.db import session_scope, utcnow
from backend.models import Job, JobStatus

log = logging.getLogger(__name__)

# Transient faults worth a retry: the database or the blob volume briefly unavailable.
TRANSIENT = (OperationalError, ConnectionError, TimeoutError)
PROGRESS_EVERY_S = 0.5


def jsonable(value: Any) -> Any:
    """Results travel as JSON (Celery, the job row): NumPy scalars and arrays become plain values."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


class JobProgress:
    """Writes a job's progress at most every PROGRESS_EVERY_S, in its own short transaction, and
    mirrors it into the Celery task state (from a task) or a callback (the CLI's progress bar)."""

    def __init__(self, task: Task | None, job_id: int, url: str,
                 echo: Callable[[float, str], None] | None = None) -> None:
        self.task, self.job_id, self.url, self.echo = task, job_id, url, echo
        self._last = 0.0

    def __call__(self, fraction: float, message: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < PROGRESS_EVERY_S:
            return
        self._last = now
        fraction = float(min(max(fraction, 0.0), 1.0))
        with session_scope(self.url) as db:
            job = db.get(Job, self.job_id)
            if job is not None and job.status == JobStatus.running:  # never over a finished job's outcome
                job.progress, job.message = fraction, message
        if self.echo is not None:
            self.echo(fraction, message)
        if self.task is not None and self.task.request.id:
            self.task.update_state(state="PROGRESS", meta={"job_id": self.job_id, "progress": fraction,
                                                           "message": message})


def job_row(db: Session, job_id: int) -> Job:
    """The job's row; the API creates it before it enqueues the task, so a missing one is an error."""
    job = db.get(Job, job_id)
    if job is None:
        raise LookupError(f"job {job_id} does not exist")
    return job


def start_job(job_id: int, url: str) -> dict[str, Any]:
    """Mark a job running and return its parameters."""
    with session_scope(url) as db:
        job = db.get(Job, job_id)
        if job is None:
            raise LookupError(f"job {job_id} does not exist")
        job.status, job.started_at, job.progress, job.error = JobStatus.running, utcnow(), 0.0, None
        return dict(job.params or {})


def fail_job(job_id: int, url: str, error: str) -> None:
    """Record a job's failure, with the error users see."""
    with session_scope(url) as db:
        job = db.get(Job, job_id)
        if job is not None:
            job.status, job.error, job.finished_at = JobStatus.failed, error, utcnow()
            job.message = f"failed: {error}"


def run_job(job_id: int, settings: Settings, work: Callable[[dict[str, Any]], dict[str, Any]]) -> dict[str, Any]:
    """Mark the job running and do its work; a transient fault propagates (Celery retries the task),
    any other failure is recorded on the job, which is what the user sees."""
    url = settings.sqlalchemy_url
    try:
        return work(start_job(job_id, url))
    except TRANSIENT:
        raise
    except Exception as exc:
        log.exception("job %d failed", job_id)
        fail_job(job_id, url, f"{type(exc).__name__}: {exc}")
        return {"job_id": job_id, "status": "failed", "error": str(exc)}
