"""Celery tasks. The backend enqueues them by name (``worker.tasks.<name>``) and never imports this module.

Tasks take ids, open their own database session and report progress through task state.
"""

from __future__ import annotations

import logging
import os
import socket

from backend.core.celery_app import get_celery

log = logging.getLogger(__name__)
app = get_celery()


@app.task(name="worker.tasks.ping")
def ping() -> dict[str, object]:
    """A health check: which worker answered (used by ``GET /api/v1/health?workers=true``)."""
    return {"worker": socket.gethostname(), "pid": os.getpid()}
