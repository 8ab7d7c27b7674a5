"""Service errors and database faults become JSON 4xx answers; nothing reaches the client as a 500."""

from __future__ import annotations

import logging

from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, DisconnectionError, IntegrityError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from backend.api.capacity import overloaded
from backend.services.accounts import AccountError
from backend.services.errors import ServiceError
from worker.perception.errors import CloudError

log = logging.getLogger(__name__)

# How long a client should wait before retrying when the database is down, restarting or exhausted.
DATABASE_RETRY_AFTER_S = 2


def raise_http(exc: ServiceError) -> None:
    raise HTTPException(exc.status_code, exc.detail) from exc


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> JSONResponse:
        # every 503 (a queue or worker unavailable, at capacity) says when to try again
        headers = {"Retry-After": "2"} if exc.status_code == 503 else None
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(AccountError)
    async def _account(_: Request, exc: AccountError) -> JSONResponse:
        headers = {"Retry-After": str(exc.retry_after)} if exc.retry_after else None
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(CloudError)
    async def _cloud(_: Request, exc: CloudError) -> JSONResponse:
        return JSONResponse({"detail": f"cloud: {exc}"}, status_code=422)

    @app.exception_handler(IntegrityError)
    async def _integrity(request: Request, exc: IntegrityError) -> JSONResponse:
        # Reached only by races the routes' own checks could not see (e.g. two bookings at once).
        log.info("integrity conflict on %s %s: %s", request.method, request.url.path, exc.orig)
        return JSONResponse({"detail": "conflicting change: the record was changed by someone else; reload and retry"},
                            status_code=409)

    @app.exception_handler(DataError)
    async def _data(request: Request, exc: DataError) -> JSONResponse:
        log.info("data error on %s %s: %s", request.method, request.url.path, exc.orig)
        return JSONResponse({"detail": "a value is out of range for the database"}, status_code=422)

    # The database down or restarting (PostgreSQL refusing connections, a connection cut mid-query,
    # SQLite locked past its busy timeout): 503 while it lasts. The pool pre-pings every checkout,
    # so once the server is back the next request reconnects by itself.
    @app.exception_handler(OperationalError)
    async def _operational(request: Request, exc: OperationalError) -> JSONResponse:
        log.warning("database unavailable on %s %s: %s", request.method, request.url.path, exc.orig)
        return overloaded("the database is unavailable or busy; retry shortly", DATABASE_RETRY_AFTER_S)

    async def _connection_lost(request: Request, exc: Exception) -> JSONResponse:
        log.warning("database connection lost on %s %s: %s", request.method, request.url.path,
                    getattr(exc, "orig", None) or exc)
        return overloaded("the connection to the database was lost; retry shortly", DATABASE_RETRY_AFTER_S)

    app.add_exception_handler(InterfaceError, _connection_lost)
    app.add_exception_handler(DisconnectionError, _connection_lost)

    @app.exception_handler(PoolTimeout)
    async def _pool_timeout(request: Request, exc: PoolTimeout) -> JSONResponse:
        # Admission keeps requests below the pool size, so this means something outside it holds
        # connections (a long transaction, a leak): say so in the log, answer like any overload.
        log.error("no database connection free within the pool timeout on %s %s: %s",
                  request.method, request.url.path, exc)
        return overloaded("the server is at capacity: no database connection was free in time; retry shortly",
                          DATABASE_RETRY_AFTER_S)
