"""The FastAPI application: REST API under /api/v1, OpenAPI at /docs, and the built frontend at /."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import anyio
from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.api.capacity import Admission, AdmissionLimit, RecognitionLimit
from backend.api.deps import caller_is_staff
from backend.api.errors import install_error_handlers
from backend.api.readiness import HealthOut, ReadinessOut, ReadyOut, check_readiness
from backend.api.routes import (
    appointments,
    auth,
    curation,
    exports,
    grasps,
    merges,
    objects,
    perception,
    queue,
    reports,
    robots,
    sessions,
    studies,
    users,
)
from backend.api.web_security import ClientAddress, SameOriginWrites, SecurityHeaders
from backend.core.blobstore import BlobStore
from backend.core.celery_app import QUEUE_BUILDS
from backend.core.config import Settings, get_settings
from backend.core.db import pool_limits, sessionmaker_for
from backend.core.forwarded import TrustedProxies
from backend.core.login_cache import LoginCache
from backend.core.replies import ReplyListener, redis_url_of
from backend.core.security import configure_password_hashing
from backend.services.sessions import SessionReaper
from backend.services.study_views import make_study_views

log = logging.getLogger(__name__)

# `GET /health?workers=true` waits up to 5 s for a worker; a few such probes at a time are plenty.
_HEALTH_THREADS = anyio.CapacityLimiter(2)

DESCRIPTION = """CrowdGrasp's REST API: accounts, RMS-style studies and sessions, robot access (rosauth MACs),
grasp records with their point clouds. Errors are JSON `{"detail": ...}` with a 4xx code.
Log in with `POST /api/v1/auth/login`; send the returned token as `Authorization: Bearer <token>`
(or let the browser carry the HttpOnly cookie). Bridges use their robot token the same way."""


class BodySizeLimit:
    """Refuse request bodies over the limit with 413, before anything parses them (also when chunked)."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await JSONResponse({"detail": f"request body over the {self.limit} byte limit"}, status_code=413)(
                scope, receive, send)
            return
        seen = 0

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge()
            return message

        try:
            await self.app(scope, counting_receive, send)
        except _TooLarge:
            await JSONResponse({"detail": f"request body over the {self.limit} byte limit"}, status_code=413)(
                scope, receive, send)


class _TooLarge(Exception):
    pass


def api_router() -> APIRouter:
    router = APIRouter()
    for module in (auth, users, robots, studies, appointments, queue, sessions, grasps, objects, perception, merges, exports,
                   curation, reports):
        router.include_router(module.router)
    router.include_router(objects.wanted_router)

    @router.get("/health", tags=["meta"], response_model=HealthOut | ReadinessOut | ReadyOut,
                responses={503: {"model": ReadinessOut | ReadyOut,
                                 "description": "deep=true: a check failed (named in `failed` for staff)"}})
    async def health(request: Request, workers: bool = False, deep: bool = False,
                     robots: bool = True) -> JSONResponse:
        """Liveness probe, public: `{"status": "ok"}` at once whatever the load (it touches neither the
        database nor a thread, and is never held back by the admission limit). With `workers=true`, also
        asks a Celery worker to answer within 5 s (`workers: "ok"` or `"unreachable"`; researchers and
        admins also get who answered).

        Readiness probe with `deep=true`: checks the database (a query and its migration revision), the
        broker (PING and queue lengths), with `workers=true` a worker, and unless `robots=false` every
        robot's bridge (a TCP connection and a recent heartbeat), all at once, each within a few seconds.
        200 when all pass, else 503 with `Retry-After`. Researchers and admins get every check's outcome
        and latency and the failed checks' names and reasons; anyone else (a load balancer, a container
        healthcheck) gets only `{"status": "ready"}` or `{"status": "not ready"}`, since the details name
        the robots, their bridges' addresses, the migration and the queues. A load balancer wants
        `deep=true&robots=false`; monitoring, with a researcher's token, wants it all."""
        settings: Settings = request.app.state.settings
        if not deep and not workers:
            return JSONResponse({"status": "ok"})
        staff = await caller_is_staff(request)
        if deep:
            report = await check_readiness(settings, workers=workers, robots=robots)
            headers = {"Retry-After": "5"} if report.failed else None
            body = report.model_dump(mode="json") if staff else {"status": report.status}
            return JSONResponse(body, status_code=503 if report.failed else 200, headers=headers)
        from backend.core.celery_app import get_celery

        def ping() -> object:
            return get_celery(settings).send_task("worker.tasks.ping", queue=QUEUE_BUILDS).get(timeout=5)

        try:
            answer = await anyio.to_thread.run_sync(ping, limiter=_HEALTH_THREADS)
        except Exception as exc:  # broker down, no worker, timeout: all mean "not reachable" here
            log.warning("worker health check failed: %s", exc)
            return JSONResponse({"status": "ok", "workers": "unreachable"})
        return JSONResponse({"status": "ok", "workers": "ok", **({"answered_by": answer} if staff else {})})

    return router


def create_app(settings: Settings | None = None, *, run_reaper: bool = True) -> FastAPI:
    settings = settings or get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    configure_password_hashing(settings.password_hash_time_cost, settings.password_hash_memory_kib)
    make_session = sessionmaker_for(settings.sqlalchemy_url, pool_limits(settings))
    replies = ReplyListener(redis_url_of(settings.celery_broker_url, settings.celery_result_backend))
    login_cache = LoginCache(settings.login_cache_seconds, settings.sqlalchemy_url)
    views = make_study_views(settings.study_view_cache_seconds, settings.sqlalchemy_url)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        # Sync routes run on anyio's default thread pool: more threads than admitted requests, so an
        # admitted request never waits for one (see backend/api/capacity.py).
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.request_threads
        await replies.start()
        login_cache.start()
        views.start()
        reaper = SessionReaper(make_session, settings) if run_reaper else None
        if reaper:
            reaper.start()
        log.info("serving up to %d requests at once (%d threads, %d+%d database connections, %.0f s pool timeout)",
                 settings.admitted_requests, settings.request_threads, settings.pool_size, settings.pool_overflow,
                 settings.db_pool_timeout_seconds)
        try:
            yield
        finally:
            if reaper:
                reaper.stop()
            await replies.stop()
            login_cache.stop()
            views.stop()

    app = FastAPI(title="CrowdGrasp", version="0.1.0", description=DESCRIPTION, lifespan=lifespan,
                  openapi_url=f"{settings.api_prefix}/openapi.json", docs_url="/docs", redoc_url=None)
    app.state.settings = settings
    app.state.sessionmaker = make_session
    app.state.blobs = BlobStore(settings.blob_root)
    app.state.replies = replies
    app.state.login_cache = login_cache
    app.state.study_views = views
    app.state.admission = Admission(settings.admitted_requests, settings.web_admission_wait_seconds)
    app.state.recognitions_in_flight = 0
    install_error_handlers(app)
    app.include_router(api_router(), prefix=settings.api_prefix)
    # Leave room for multipart framing around the largest allowed cloud.
    app.add_middleware(AdmissionLimit, admission=app.state.admission, api_prefix=settings.api_prefix)
    app.add_middleware(RecognitionLimit, state=app.state, limit=settings.recognition_max_in_flight,
                       api_prefix=settings.api_prefix)
    app.add_middleware(BodySizeLimit, limit=settings.max_upload_bytes + 1024 * 1024)
    # outermost last: every answer (a 413 or 503 included) gets the headers; the client address is
    # known before anything counts requests by it
    app.add_middleware(SameOriginWrites, cookie_name=settings.session_cookie_name,
                       allowed_origins=settings.allowed_origins)
    app.add_middleware(ClientAddress, trusted=TrustedProxies(settings.trusted_proxies))
    app.add_middleware(SecurityHeaders, docs_path="/docs", hsts_seconds=settings.hsts_seconds)
    _mount_frontend(app, settings)
    return app


def _mount_frontend(app: FastAPI, settings: Settings) -> None:
    dist = settings.frontend_dist
    index = dist / "index.html"

    @app.get("/{path:path}", include_in_schema=False, response_model=None)
    def frontend(path: str) -> Response:
        if path.startswith(settings.api_prefix.strip("/")):
            return JSONResponse({"detail": f"no API endpoint at /{path}"}, status_code=404)
        candidate = (dist / path).resolve()
        if path and candidate.is_file() and dist.resolve() in candidate.parents:
            return FileResponse(candidate)
        if index.is_file():
            return FileResponse(index)  # single-page app: the client router handles the path
        return HTMLResponse("<h1>CrowdGrasp</h1><p>The frontend is not built: run <code>make frontend</code>. "
                            "The API is at <a href='/docs'>/docs</a>.</p>")
