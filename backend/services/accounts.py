"""Creating accounts, logging in (with rate limits) and logging out."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from backend.core.config import Settings
from backend.core.db import utcnow
from backend.core.security import hash_password, new_token, token_digest, verify_password
from backend.models import AuthToken, LoginAttempt, Role, User

log = logging.getLogger(__name__)


class AccountError(Exception):
    def __init__(self, status_code: int, detail: str, retry_after: int | None = None) -> None:
        super().__init__(detail)
        self.status_code, self.detail, self.retry_after = status_code, detail, retry_after


def normalise_email(email: str) -> str:
    return email.strip().lower()


def create_user(db: Session, email: str, password: str | None, role: Role = Role.participant, display_name: str = "",
                *, password_hash: str | None = None) -> User:
    """A new account. Pass ``password_hash`` (from ``hash_password_off_loop``) instead of ``password``
    when the caller hashed it already, off the request thread."""
    email = normalise_email(email)
    if db.scalar(select(User.id).where(User.email == email)) is not None:
        raise AccountError(409, f"an account with email {email} already exists")
    if password_hash is None:
        if password is None:
            raise ValueError("create_user needs a password or its hash")
        password_hash = hash_password(password)
    user = User(email=email, password_hash=password_hash, role=role, display_name=display_name or email.split("@")[0])
    db.add(user)
    db.flush()
    log.info("created %s account %s (id %d)", role.value, email, user.id)
    return user


def create_guest(db: Session) -> User:
    user = User(email=None, password_hash=None, role=Role.participant, display_name="Guest", is_anonymous=True)
    db.add(user)
    db.flush()
    user.display_name = f"Guest {user.id}"
    return user


def issue_login_token(db: Session, user: User, settings: Settings) -> tuple[str, AuthToken]:
    token = new_token()
    row = AuthToken(token_hash=token_digest(token), user_id=user.id,
                    expires_at=utcnow() + timedelta(minutes=settings.auth_token_ttl_minutes))
    db.add(row)
    db.flush()
    return token, row


#: The ``email`` of a login_attempts row that records a guest account started from ``ip`` (no email
#: has no "@", so it never counts as an account's failure).
GUEST_MARKER = "(guest)"


def _retry_after(oldest: datetime | None, window_s: int) -> int:
    """Seconds until the oldest counted attempt leaves the window (and the limit lets one more through)."""
    if oldest is None:
        return window_s
    return max(1, min(window_s, int((oldest + timedelta(seconds=window_s) - utcnow()).total_seconds()) + 1))


def _in_minutes(seconds: int) -> str:
    minutes = max(1, round(seconds / 60))
    return "a minute" if minutes == 1 else f"{minutes} minutes"


def check_login_rate(db: Session, email: str, ip: str, settings: Settings) -> None:
    """Refuse when this address had too many failures for this account, or too many attempts of any
    kind, in the window. An account is never locked as such: its owner, from their own address, still
    logs in while someone elsewhere guesses its password (each guessing address is slowed instead)."""
    since = utcnow() - timedelta(seconds=settings.login_window_seconds)
    failures, oldest = db.execute(select(func.count(), func.min(LoginAttempt.at)).where(
        LoginAttempt.email == email, LoginAttempt.ip == ip, LoginAttempt.at >= since,
        LoginAttempt.success.is_(False))).one()
    if (failures or 0) >= settings.login_max_failures_per_account:
        wait = _retry_after(oldest, settings.login_window_seconds)
        raise AccountError(429, f"too many failed logins for {email} from this address; try again in "
                                f"{_in_minutes(wait)}", retry_after=wait)
    attempts, oldest = db.execute(select(func.count(), func.min(LoginAttempt.at)).where(
        LoginAttempt.ip == ip, LoginAttempt.at >= since, LoginAttempt.email != GUEST_MARKER)).one()
    if (attempts or 0) >= settings.login_max_attempts_per_ip:
        wait = _retry_after(oldest, settings.login_window_seconds)
        raise AccountError(429, f"too many login attempts from this address; try again in {_in_minutes(wait)}",
                           retry_after=wait)


def check_guest_rate(db: Session, ip: str, settings: Settings) -> None:
    """Refuse a new guest account when this address started too many within the guest window."""
    since = utcnow() - timedelta(seconds=settings.guest_window_seconds)
    started, oldest = db.execute(select(func.count(), func.min(LoginAttempt.at)).where(
        LoginAttempt.email == GUEST_MARKER, LoginAttempt.ip == ip, LoginAttempt.at >= since)).one()
    if (started or 0) >= settings.guest_max_per_ip:
        wait = _retry_after(oldest, settings.guest_window_seconds)
        raise AccountError(429, f"Too many guest accounts were started from your network in the last few minutes. "
                                f"Please try again in {_in_minutes(wait)}, or register and log in with an email "
                                "address.", retry_after=wait)


def _trim_attempts(db: Session, settings: Settings) -> None:
    """Old attempts are only needed for the windows; trim them as we go."""
    keep_s = 2 * max(settings.login_window_seconds, settings.guest_window_seconds)
    db.execute(delete(LoginAttempt).where(LoginAttempt.at < utcnow() - timedelta(seconds=keep_s)))


def start_guest(db: Session, ip: str, settings: Settings) -> User:
    """A guest account for a visitor from ``ip``, within the per-address guest limit (counted in the
    login_attempts table, so the limit holds across API processes)."""
    check_guest_rate(db, ip, settings)
    db.add(LoginAttempt(email=GUEST_MARKER, ip=ip, success=True))
    _trim_attempts(db, settings)
    return create_guest(db)


@dataclass(frozen=True)
class LoginCandidate:
    """What a login checks the password against, read in one short transaction before the (slow)
    hash comparison, so no connection is held while it runs."""

    email: str
    user_id: int | None
    password_hash: str | None


def login_candidate(db: Session, email: str, ip: str, settings: Settings) -> LoginCandidate:
    """Apply the rate limits and look the account up; ends the transaction (gives the connection back)."""
    email = normalise_email(email)
    try:
        check_login_rate(db, email, ip, settings)
        user = db.scalar(select(User).where(User.email == email))
        return LoginCandidate(email, user.id if user else None, user.password_hash if user else None)
    finally:
        db.rollback()


def complete_login(db: Session, candidate: LoginCandidate, password_ok: bool, ip: str,
                   settings: Settings) -> tuple[str, AuthToken]:
    """Record the attempt and, when the password matched, issue a login token."""
    email = candidate.email
    user = db.get(User, candidate.user_id) if candidate.user_id is not None else None
    ok = password_ok and user is not None and user.password_hash == candidate.password_hash
    db.add(LoginAttempt(email=email, ip=ip, success=ok))
    _trim_attempts(db, settings)
    if not ok or user is None:
        db.commit()  # the failure must count even though the request fails
        raise AccountError(401, "wrong email or password")
    if not user.is_active:
        db.commit()
        raise AccountError(403, "this account is deactivated")
    token, row = issue_login_token(db, user, settings)
    db.commit()
    return token, row


def login(db: Session, email: str, password: str, ip: str, settings: Settings) -> tuple[str, AuthToken]:
    """A whole login in the calling thread (scripts and tests; the API splits it around the hash)."""
    candidate = login_candidate(db, email, ip, settings)
    return complete_login(db, candidate, verify_password(password, candidate.password_hash), ip, settings)

