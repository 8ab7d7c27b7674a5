"""Service errors and database faults become JSON 4xx answers; nothing reaches the client as a 500."""

from __future__ import annotations

import logging

from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, IntegrityError, OperationalError

from backend.services.accounts import AccountError
from backend.services.errors import ServiceError
from worker.perception.errors import CloudError

log = logging.getLogger(__name__)


def raise_http(exc: ServiceError) -> None:
    raise HTTPException(exc.status_code, exc.detail) from exc


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)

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

    @app.exception_handler(OperationalError)
    async def _operational(request: Request, exc: OperationalError) -> JSONResponse:
        log.warning("database unavailable on %s %s: %s", request.method, request.url.path, exc.orig)
        return JSONResponse({"detail": "the database is busy or unavailable; retry shortly"}, status_code=503,
                            headers={"Retry-After": "2"})
