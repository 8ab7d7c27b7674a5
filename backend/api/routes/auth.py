"""Accounts: register, log in (cookie + bearer token), log out, guest sessions."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, Response, status

from backend.api.deps import CurrentToken, SessionDep, SettingsDep
from backend.core.config import Settings
from backend.models import AuthToken, User
from backend.schemas import LoginIn, LoginOut, Message, RegisterIn, UserOut
from backend.services import accounts

router = APIRouter(prefix="/auth", tags=["auth"])


def client_ip(request: Request) -> str:
    return request.client.host if request.client else "unknown"


def _set_cookie(response: Response, settings: Settings, token: str, row: AuthToken) -> None:
    response.set_cookie(settings.session_cookie_name, token, httponly=True, samesite="lax",
                        secure=settings.cookie_secure, expires=row.expires_at, path="/")


def _login_out(token: str, row: AuthToken, user: User) -> LoginOut:
    return LoginOut(access_token=token, expires_at=row.expires_at, user=UserOut.model_validate(user))


def _raise(exc: accounts.AccountError) -> None:
    headers = {"Retry-After": str(exc.retry_after)} if exc.retry_after else None
    raise HTTPException(exc.status_code, exc.detail, headers=headers) from exc


@router.post("/register", response_model=LoginOut, status_code=status.HTTP_201_CREATED)
def register(body: RegisterIn, db: SessionDep, settings: SettingsDep, response: Response) -> LoginOut:
    """Create a participant account and log it in. Anyone may call this."""
    try:
        user = accounts.create_user(db, body.email, body.password, display_name=body.display_name)
    except accounts.AccountError as exc:
        _raise(exc)
    token, row = accounts.issue_login_token(db, user, settings)
    db.commit()
    _set_cookie(response, settings, token, row)
    return _login_out(token, row, user)


@router.post("/login", response_model=LoginOut)
def login(body: LoginIn, request: Request, db: SessionDep, settings: SettingsDep, response: Response) -> LoginOut:
    """Log in with email and password. Sets an HttpOnly, SameSite=Lax cookie and returns a bearer token.

    Rate-limited: after repeated failures for one account, or too many attempts from one address,
    answers 429 with `Retry-After`.
    """
    try:
        token, row = accounts.login(db, body.email, body.password, client_ip(request), settings)
    except accounts.AccountError as exc:
        _raise(exc)
    _set_cookie(response, settings, token, row)
    return _login_out(token, row, row.user)


@router.post("/guest", response_model=LoginOut, status_code=status.HTTP_201_CREATED)
def guest(db: SessionDep, settings: SettingsDep, response: Response) -> LoginOut:
    """Start an anonymous participant account (for studies that allow anonymous participants)."""
    user = accounts.create_guest(db)
    token, row = accounts.issue_login_token(db, user, settings)
    db.commit()
    _set_cookie(response, settings, token, row)
    return _login_out(token, row, user)


@router.post("/logout", response_model=Message)
def logout(token: CurrentToken, db: SessionDep, settings: SettingsDep, response: Response) -> Message:
    """Revoke the current login (cookie or bearer token) and clear the cookie."""
    token.revoked = True
    db.commit()
    response.delete_cookie(settings.session_cookie_name, path="/")
    return Message(detail="logged out")
