"""Request dependencies: database session, settings, blob store, the caller (user or robot)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from typing import Annotated, TypeVar

import anyio
from fastapi import Depends, HTTPException, Path, Request, status
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, joinedload

from backend.core.blobstore import BlobStore
from backend.core.config import Settings
from backend.core.db import utcnow
from backend.core.login_cache import LoginCache
from backend.core.security import token_digest
from backend.models import AuthToken, Robot, Role, User

log = logging.getLogger(__name__)

Row = TypeVar("Row")

# Dependencies that do no I/O are `async def`: FastAPI runs a sync one on a pool thread, a hop per
# dependency per request that costs time and takes threads the routes need.

async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


# Teardowns give connections back: they must never wait behind requests for a thread (a request
# waiting for a connection would then wait for itself), so they have threads of their own.
_TEARDOWN_THREADS = anyio.CapacityLimiter(64)


def _end_session(session: Session) -> None:
    try:
        session.rollback()  # anything a route did not commit explicitly is discarded
    except SQLAlchemyError as exc:  # the database went away mid-request: the pool discards the connection
        log.info("rolling back a request's session failed: %s", exc)
    finally:
        session.close()


async def get_db(request: Request) -> AsyncIterator[Session]:
    """One session per request; its connection is taken on the route's first query (making the
    session does no I/O) and given back at the end, on the teardown threads."""
    session: Session = request.app.state.sessionmaker()
    try:
        yield session
    finally:
        if not session.in_transaction():  # no query was made: no connection to give back, no I/O
            session.close()
        else:
            with anyio.CancelScope(shield=True):  # a client that went away still gives the connection back
                await anyio.to_thread.run_sync(_end_session, session, limiter=_TEARDOWN_THREADS)


async def release_request_capacity(request: Request, db: Session) -> None:
    """Give back this request's database connection and its admission place before a long wait that
    needs neither (a queue stream, a recognition waiting for its worker), so the wait does not count
    against the requests the process can serve. The session stays usable: a later query takes a
    connection again."""
    await anyio.to_thread.run_sync(db.close, limiter=_TEARDOWN_THREADS)
    ticket = getattr(request.state, "admission", None)
    if ticket is not None:
        ticket.release()


async def get_blobs(request: Request) -> BlobStore:
    return request.app.state.blobs


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_db)]
BlobsDep = Annotated[BlobStore, Depends(get_blobs)]


async def bearer_or_cookie(request: Request, settings: SettingsDep) -> str | None:
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip() or None
    return request.cookies.get(settings.session_cookie_name)


def _login_token(db: Session, digest: str) -> AuthToken | None:
    # the user comes in the same query: every authenticated request reads it
    row = db.scalar(select(AuthToken).options(joinedload(AuthToken.user)).where(AuthToken.token_hash == digest))
    if row is None or row.revoked or row.expires_at <= utcnow():
        return None
    return row


async def _resolve_login(request: Request, db: Session, token: str | None) -> AuthToken | None:
    """The caller's login: from this process's login cache (no query, no thread), else from the database
    on a worker thread, then kept in the cache."""
    if not token:
        return None
    digest = token_digest(token)
    cache: LoginCache = request.app.state.login_cache
    cached = cache.get(digest, utcnow())
    if cached is not None:
        return cached.attach(db)
    generation = cache.generation
    row = await anyio.to_thread.run_sync(_login_token, db, digest)
    if row is not None:
        cache.put(digest, row, generation)
    return row


def login_generation(request: Request) -> int:
    """The login cache's generation, read before a login is issued (see ``remember_login``)."""
    cache: LoginCache = request.app.state.login_cache
    return cache.generation


def remember_login(request: Request, token: str, row: AuthToken, generation: int) -> None:
    """Keep a login just issued (committed) in this process's cache, unless the cache was cleared since
    ``generation``: a participant's first requests then need no login query, and a crowd that logs in
    at once does not miss the cache all together on its first reads."""
    cache: LoginCache = request.app.state.login_cache
    cache.put(token_digest(token), row, generation)


NOT_LOGGED_IN = "not logged in: log in or send a valid bearer token"


def not_logged_in() -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, NOT_LOGGED_IN, headers={"WWW-Authenticate": "Bearer"})


async def get_current_token(request: Request, db: SessionDep,
                            token: Annotated[str | None, Depends(bearer_or_cookie)]) -> AuthToken:
    row = await _resolve_login(request, db, token)
    if row is None:
        raise not_logged_in()
    if not row.user.is_active:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this account is deactivated")
    return row


async def get_current_user(token: Annotated[AuthToken, Depends(get_current_token)]) -> User:
    return token.user


async def get_optional_user(request: Request, db: SessionDep,
                            token: Annotated[str | None, Depends(bearer_or_cookie)]) -> User | None:
    row = await _resolve_login(request, db, token)
    return row.user if row is not None and row.user.is_active else None


CurrentToken = Annotated[AuthToken, Depends(get_current_token)]
CurrentUser = Annotated[User, Depends(get_current_user)]
OptionalUser = Annotated[User | None, Depends(get_optional_user)]


async def require_researcher(user: CurrentUser) -> User:
    if user.role not in (Role.researcher, Role.admin):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs a researcher or admin account")
    return user


async def require_admin(user: CurrentUser) -> User:
    if user.role != Role.admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs an admin account")
    return user


ResearcherUser = Annotated[User, Depends(require_researcher)]
AdminUser = Annotated[User, Depends(require_admin)]


def get_optional_robot(db: SessionDep, request: Request) -> Robot | None:
    header = request.headers.get("authorization", "")
    if not header.lower().startswith("bearer "):
        return None
    return db.scalar(select(Robot).where(Robot.token_hash == token_digest(header[7:].strip())))


def get_current_robot(robot: Annotated[Robot | None, Depends(get_optional_robot)]) -> Robot:
    if robot is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "this needs a robot token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})
    return robot


CurrentRobot = Annotated[Robot, Depends(get_current_robot)]
OptionalRobot = Annotated[Robot | None, Depends(get_optional_robot)]


def is_staff(user: User) -> bool:
    return user.role in (Role.researcher, Role.admin)


async def caller_is_staff(request: Request) -> bool:
    """Whether the request's login (bearer token or cookie) is an active researcher's or admin's, for a
    route that answers anyone but tells staff more. Without a token it costs nothing (no session)."""
    token = await bearer_or_cookie(request, request.app.state.settings)
    if not token:
        return False
    session: Session = request.app.state.sessionmaker()
    try:
        row = await _resolve_login(request, session, token)
        return row is not None and row.user.is_active and is_staff(row.user)
    except SQLAlchemyError as exc:  # the database is down: nobody can be told more (`crowdgrasp health` can)
        log.info("could not check a login for a health probe: %s", exc)
        return False
    finally:
        if not session.in_transaction():  # a cached login: no connection was taken
            session.close()
        else:
            with anyio.CancelScope(shield=True):
                await anyio.to_thread.run_sync(_end_session, session, limiter=_TEARDOWN_THREADS)


def get_or_404(db: Session, model: type[Row], item_id: int, what: str) -> Row:
    obj = db.get(model, item_id)
    if obj is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"{what} {item_id} not found")
    return obj


# Path and query ids are bounded so an absurd number is a 422, not a database overflow.
ItemId = Annotated[int, Path(ge=1, le=2_147_483_647)]
