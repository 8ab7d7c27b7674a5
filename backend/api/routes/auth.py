"""Accounts: register, log in (cookie + bearer token), log out, guest sessions."""

from __future__ import annotations

from collections.abc import Awaitable
from typing import NoReturn, TypeVar

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.concurrency import run_in_threadpool

from backend.api.capacity import admission_suspended
from backend.api.deps import CurrentToken, SessionDep, SettingsDep, login_generation, remember_login
from backend.core.config import Settings
from backend.core.security import HashingBusy, hash_password_off_loop, verify_password_off_loop
from backend.models import AuthToken, User
from backend.schemas import LoginIn, LoginOut, Message, RegisterIn, UserOut
from backend.services import accounts

router = APIRouter(prefix="/auth", tags=["auth"])
T = TypeVar("T")


def client_ip(request: Request) -> str:
    """The client's address: the connection's peer, or behind a trusted proxy the address it forwarded
    (``backend.api.web_security.ClientAddress`` rewrote the scope)."""
    return request.client.host if request.client else "unknown"


def _set_cookie(response: Response, settings: Settings, token: str, row: AuthToken) -> None:
    response.set_cookie(settings.session_cookie_name, token, httponly=True, samesite="lax",
                        secure=settings.cookie_secure, expires=row.expires_at, path="/")


def _login_out(token: str, row: AuthToken, user: User) -> LoginOut:
    return LoginOut(access_token=token, expires_at=row.expires_at, user=UserOut.model_validate(user))


def _raise(exc: accounts.AccountError) -> NoReturn:
    headers = {"Retry-After": str(exc.retry_after)} if exc.retry_after else None
    raise HTTPException(exc.status_code, exc.detail, headers=headers) from exc


async def _off_request(request: Request, hashing: Awaitable[T]) -> T:
    """Run a password hash without holding an admission place (it needs no database), or 503 at once
    when too many are queued already."""
    try:
        async with admission_suspended(request):
            return await hashing
    except HashingBusy as exc:
        raise HTTPException(503, f"too many logins and registrations at once ({exc}); retry in 1 s",
                            headers={"Retry-After": "1"}) from exc


@router.post("/register", response_model=LoginOut, status_code=status.HTTP_201_CREATED)
async def register(body: RegisterIn, request: Request, db: SessionDep, settings: SettingsDep,
                   response: Response) -> LoginOut:
    """Create a participant account and log it in. Anyone may call this."""
    # The password is hashed first, on the hashing threads, before the database is touched.
    password_hash = await _off_request(request, hash_password_off_loop(body.password))

    def store() -> LoginOut:
        generation = login_generation(request)
        try:
            user = accounts.create_user(db, body.email, None, display_name=body.display_name,
                                        password_hash=password_hash)
        except accounts.AccountError as exc:
            _raise(exc)
        token, row = accounts.issue_login_token(db, user, settings)
        db.commit()
        remember_login(request, token, row, generation)
        _set_cookie(response, settings, token, row)
        return _login_out(token, row, user)

    return await run_in_threadpool(store)


@router.post("/login", response_model=LoginOut)
async def login(body: LoginIn, request: Request, db: SessionDep, settings: SettingsDep, response: Response) -> LoginOut:
    """Log in with email and password. Sets an HttpOnly, SameSite=Lax cookie and returns a bearer token.

    Rate-limited: after repeated failures for one account, or too many attempts from one address,
    answers 429 with `Retry-After`.
    """
    ip = client_ip(request)
    try:
        candidate = await run_in_threadpool(accounts.login_candidate, db, body.email, ip, settings)
        # no connection is held while the hash is compared
        password_ok = await _off_request(request, verify_password_off_loop(body.password, candidate.password_hash))

        def complete() -> LoginOut:
            generation = login_generation(request)
            token, row = accounts.complete_login(db, candidate, password_ok, ip, settings)
            remember_login(request, token, row, generation)
            _set_cookie(response, settings, token, row)
            return _login_out(token, row, row.user)

        return await run_in_threadpool(complete)
    except accounts.AccountError as exc:
        _raise(exc)


@router.post("/guest", response_model=LoginOut, status_code=status.HTTP_201_CREATED)
def guest(request: Request, db: SessionDep, settings: SettingsDep, response: Response) -> LoginOut:
    """Start an anonymous participant account (for studies that allow anonymous participants).

    Rate-limited per client address: beyond `CROWDGRASP_GUEST_MAX_PER_IP` within the guest window,
    answers 429 with `Retry-After`."""
    generation = login_generation(request)
    try:
        user = accounts.start_guest(db, client_ip(request), settings)
    except accounts.AccountError as exc:
        _raise(exc)
    token, row = accounts.issue_login_token(db, user, settings)
    db.commit()
    remember_login(request, token, row, generation)
    _set_cookie(response, settings, token, row)
    return _login_out(token, row, user)


@router.post("/logout", response_model=Message)
def logout(token: CurrentToken, db: SessionDep, settings: SettingsDep, response: Response) -> Message:
    """Revoke the current login (cookie or bearer token) and clear the cookie."""
    token.revoked = True
    db.commit()
    response.delete_cookie(settings.session_cookie_name, path="/")
    return Message(detail="logged out")
