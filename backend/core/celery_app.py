"""The Celery application shared by the backend (which only enqueues, by task name) and the workers.

The web process never imports the task modules: ``include`` is read only when a worker starts,
so Open3D stays out of the API server.
"""

from __future__ import annotations

import importlib.util
from functools import lru_cache

from celery import Celery
from kombu.transport import TRANSPORT_ALIASES

from backend.core.config import Settings, get_settings

QUEUE_BUILDS = "builds"
QUEUE_RECOGNITION = "recognition"
QUEUE_REGISTRATION = "registration"

# `sqla+sqlite://` URLs (the embedded broker) name their transport by this alias: kombu's SQL transport
# with a visibility timeout (backend/core/embedded_broker.py), so a dead worker's task comes back.
TRANSPORT_ALIASES["sqla"] = "backend.core.embedded_broker:EmbeddedTransport"


def make_celery(settings: Settings | None = None) -> Celery:
    settings = settings or get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    # Task modules load only in worker processes (and only once they exist in this install).
    include = [name for name in ("worker.tasks", "worker.merge_tasks") if importlib.util.find_spec(name) is not None]
    app = Celery("crowdgrasp", broker=settings.celery_broker_url, backend=settings.celery_result_backend,
                 include=include)
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_track_started=True,
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        result_extended=True,
        task_default_queue=QUEUE_BUILDS,
        task_routes={
            "worker.tasks.build_models": {"queue": QUEUE_BUILDS},
            "worker.tasks.evaluate": {"queue": QUEUE_BUILDS},
            "worker.tasks.register_pair": {"queue": QUEUE_REGISTRATION},
            "worker.tasks.recognize": {"queue": QUEUE_RECOGNITION},
            "worker.merge_tasks.train_merge_classifier": {"queue": QUEUE_BUILDS},
        },
        broker_connection_retry_on_startup=True,
        broker_transport_options=_transport_options(settings),
    )
    return app


def _transport_options(settings: Settings) -> dict[str, float]:
    """With acks_late on Redis, a dead worker's unacknowledged task is re-queued after the visibility
    timeout (the SQL transport passes its options to create_engine, so it gets none)."""
    if settings.celery_broker_url.startswith(("redis://", "rediss://", "redis+socket://")):
        return {"visibility_timeout": settings.broker_visibility_timeout_seconds}
    return {}


@lru_cache
def _celery_for(broker_url: str, result_backend: str, data_dir: str) -> Celery:
    return make_celery(Settings(broker_url=broker_url, result_backend=result_backend, data_dir=data_dir))


def get_celery(settings: Settings | None = None) -> Celery:
    """The Celery app for these settings (the process-wide ones by default), made once."""
    settings = settings or get_settings()
    return _celery_for(settings.celery_broker_url, settings.celery_result_backend, str(settings.data_dir))
