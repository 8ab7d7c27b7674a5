"""Passwords, opaque login/robot tokens, and rosauth-style MACs for robot access."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import asdict, dataclass

import anyio
from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError


@dataclass(frozen=True)
class _Hashing:
    hasher: PasswordHasher
    dummy_hash: str  # verifying against this keeps a login for an unknown email as slow as a known one's


_hashing: _Hashing | None = None


def configure_password_hashing(time_cost: int, memory_kib: int) -> None:
    """argon2id at this cost from now on, in this process (``create_app`` passes its Settings' cost)."""
    global _hashing
    current = _hashing
    if current is not None and (current.hasher.time_cost, current.hasher.memory_cost) == (time_cost, memory_kib):
        return
    hasher = PasswordHasher(time_cost=time_cost, memory_cost=memory_kib)
    _hashing = _Hashing(hasher, hasher.hash("not-a-real-password"))


def _configured() -> _Hashing:
    if _hashing is None:  # a command without an app: the process-wide settings' cost
        from backend.core.config import get_settings

        settings = get_settings()
        configure_password_hashing(settings.password_hash_time_cost, settings.password_hash_memory_kib)
    assert _hashing is not None
    return _hashing


def hash_password(password: str) -> str:
    return _configured().hasher.hash(password)


def verify_password(password: str, password_hash: str | None) -> bool:
    hashing = _configured()
    try:  # an unknown account still costs one verification (against the dummy), so timing tells nothing
        return hashing.hasher.verify(password_hash or hashing.dummy_hash, password) and password_hash is not None
    except (VerificationError, InvalidHashError):
        return False


# argon2 costs tens of milliseconds of CPU (the C code releases the GIL). Requests hash on this small
# pool of their own, never on the event loop and never while holding a database connection, so a
# burst of registrations or logins queues here instead of taking the threads the reads need.
# Beyond MAX_HASHES_WAITING queued hashes (a second or two of work) a request is refused at once.
_HASH_THREADS = anyio.CapacityLimiter(2)
MAX_HASHES_WAITING = 32


class HashingBusy(Exception):
    """More passwords are waiting to be hashed than the server gets through in a second or two."""


def _check_hash_queue() -> None:
    if _HASH_THREADS.statistics().tasks_waiting >= MAX_HASHES_WAITING:
        raise HashingBusy(f"{MAX_HASHES_WAITING} logins and registrations are already waiting")


async def hash_password_off_loop(password: str) -> str:
    _check_hash_queue()
    return await anyio.to_thread.run_sync(hash_password, password, limiter=_HASH_THREADS)


async def verify_password_off_loop(password: str, password_hash: str | None) -> bool:
    _check_hash_queue()
    return await anyio.to_thread.run_sync(verify_password, password, password_hash, limiter=_HASH_THREADS)


def new_token() -> str:
    return secrets.token_urlsafe(32)


def token_digest(token: str) -> str:
    """Tokens are stored only as their sha256, so a database leak grants no access."""
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass(frozen=True)
class MacFields:
    """The fields of a rosbridge ``auth`` op (rosauth's Authentication.srv)."""

    mac: str
    client: str
    dest: str
    rand: str
    t: int
    level: str
    end: int

    def as_dict(self) -> dict[str, str | int]:
        return asdict(self)


def rosauth_mac(secret: str, client: str, dest: str, rand: str, t: int, level: str, end: int) -> str:
    """rosauth's MAC: sha512 over the plain concatenation, t and end as decimal integer seconds."""
    return hashlib.sha512(f"{secret}{client}{dest}{rand}{int(t)}{level}{int(end)}".encode()).hexdigest()


def issue_mac(secret: str, client: str, dest: str, level: str, t: int, end: int) -> MacFields:
    rand = secrets.token_hex(16)
    return MacFields(rosauth_mac(secret, client, dest, rand, t, level, end), client, dest, rand, t, level, end)


def mac_matches(secret: str, fields: MacFields) -> bool:
    expected = rosauth_mac(secret, fields.client, fields.dest, fields.rand, fields.t, fields.level, fields.end)
    return hmac.compare_digest(expected, fields.mac)
