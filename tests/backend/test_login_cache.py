"""The login cache: an authenticated read costs no login query, and no change to an account or a login
is ever served stale, whichever process commits it (SQLite and PostgreSQL)."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path

from sqlalchemy import event

from backend.core.db import engine_for
from backend.core.login_cache import LoginCache
from backend.models import AuthToken, User
from tests.backend.conftest import Api, now

ROOT = Path(__file__).resolve().parents[2]


def _login(api: Api, email: str = "cache@example.com") -> tuple[str, int]:
    registered = api.post("/auth/register", json={"email": email, "password": "a-good-password"})
    assert registered.status_code == 201, registered.text
    return registered.json()["access_token"], registered.json()["user"]["id"]


@contextmanager
def statements(url: str) -> Iterator[list[str]]:
    """Every SQL statement sent on the database's engine while the block runs."""
    sent: list[str] = []

    def record(_conn: object, _cursor: object, statement: str, *_: object) -> None:
        sent.append(statement)

    engine = engine_for(url)
    event.listen(engine, "before_cursor_execute", record)
    try:
        yield sent
    finally:
        event.remove(engine, "before_cursor_execute", record)


def test_a_repeated_read_makes_no_login_query(api: Api) -> None:
    token, _ = _login(api)
    assert api.get("/users/me", token).status_code == 200  # the first read checks the login in the database
    with statements(api.settings.sqlalchemy_url) as sent:
        again = api.get("/users/me", token)
    assert again.status_code == 200 and again.json()["email"] == "cache@example.com"
    assert sent == []


def test_a_login_just_issued_is_kept_from_its_first_read(api: Api) -> None:
    """Register, log in and guest logins are cached when issued: a crowd arriving at once does not make a
    login query each on its first reads."""
    registered, _ = _login(api, "fresh@example.com")
    logged_in = api.post("/auth/login", json={"email": "fresh@example.com", "password": "a-good-password"})
    guest = api.post("/auth/guest")
    assert logged_in.status_code == 200 and guest.status_code == 201
    for token in (registered, logged_in.json()["access_token"], guest.json()["access_token"]):
        with statements(api.settings.sqlalchemy_url) as sent:
            me = api.get("/users/me", token)
        assert me.status_code == 200, me.text
        assert not [s for s in sent if "auth_tokens" in s], sent
    assert api.post("/auth/logout", registered).status_code == 200  # and a logout still applies at once
    assert api.get("/users/me", registered).status_code == 401


def test_changes_through_the_api_apply_at_once(api: Api) -> None:
    token, user_id = _login(api)
    assert api.get("/users/me", token).json()["tutorial_done"] is False
    assert api.patch("/users/me", token, json={"tutorial_done": True, "display_name": "Cached"}).status_code == 200
    me = api.get("/users/me", token).json()
    assert me["tutorial_done"] is True and me["display_name"] == "Cached"
    with api.session() as db:  # and the change was stored, not only kept in memory
        stored = db.get(User, user_id)
        assert stored is not None and stored.tutorial_done and stored.display_name == "Cached"
    assert api.post("/auth/logout", token).status_code == 200
    assert api.get("/users/me", token).status_code == 401


def _commit_in_another_process(url: str, code: str) -> None:
    script = ("from sqlalchemy import select\n"
              "from backend.core.db import session_scope\n"
              "from backend.models import AuthToken, User\n"
              f"with session_scope({url!r}) as db:\n    {code}\n")
    subprocess.run([sys.executable, "-c", script], check=True, cwd=ROOT, timeout=60)


def _eventually(check: object, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():  # type: ignore[operator]
            return True
        time.sleep(0.05)
    return bool(check())  # type: ignore[operator]


def test_a_change_committed_by_another_process_clears_the_cache(api: Api) -> None:
    token, user_id = _login(api)
    listener = api.app.state.login_cache.listener  # type: ignore[attr-defined]
    if listener is not None:  # PostgreSQL: LISTEN is in place
        assert listener.listening.wait(10)
    assert api.get("/users/me", token).json()["display_name"] != "Renamed elsewhere"  # now in the cache
    url = api.settings.sqlalchemy_url
    _commit_in_another_process(url, f"db.get(User, {user_id}).display_name = 'Renamed elsewhere'")
    assert _eventually(lambda: api.get("/users/me", token).json()["display_name"] == "Renamed elsewhere")
    _commit_in_another_process(url, f"db.get(User, {user_id}).is_active = False")
    assert _eventually(lambda: api.get("/users/me", token).status_code == 403)
    _commit_in_another_process(url, f"db.get(User, {user_id}).is_active = True\n    "
                                    f"db.scalars(select(AuthToken).where(AuthToken.user_id == {user_id})).first().revoked = True")
    assert _eventually(lambda: api.get("/users/me", token).status_code == 401)


def _login_row(user_id: int, *, expires_in: timedelta, revoked: bool = False) -> AuthToken:
    user = User(id=user_id, email=f"u{user_id}@example.com", display_name="", role="participant", is_active=True,
                is_anonymous=False, tutorial_done=False, password_hash=None, created_at=now())
    return AuthToken(id=user_id, token_hash=f"digest-{user_id}", user_id=user_id, user=user, created_at=now(),
                     expires_at=now() + expires_in, revoked=revoked)


def test_a_login_read_before_a_clear_is_not_kept(tmp_path: Path) -> None:
    cache = LoginCache(30, f"sqlite:///{tmp_path / 'x.db'}")
    try:
        generation = cache.generation
        cache.clear()  # a change committed while the request was between its query and storing it
        cache.put("digest-1", _login_row(1, expires_in=timedelta(hours=1)), generation)
        assert cache.get("digest-1", now()) is None
        cache.put("digest-1", _login_row(1, expires_in=timedelta(hours=1)), cache.generation)
        assert cache.get("digest-1", now()) is not None
    finally:
        cache.stop()


def test_expired_and_revoked_logins_are_never_served(tmp_path: Path) -> None:
    cache = LoginCache(30, f"sqlite:///{tmp_path / 'x.db'}")
    try:
        cache.put("digest-2", _login_row(2, expires_in=timedelta(seconds=1)), cache.generation)
        assert cache.get("digest-2", now()) is not None
        assert cache.get("digest-2", now() + timedelta(seconds=2)) is None  # past the login's own expiry
        cache.put("digest-3", _login_row(3, expires_in=timedelta(hours=1), revoked=True), cache.generation)
        assert cache.get("digest-3", now()) is None
        short = LoginCache(0.05, f"sqlite:///{tmp_path / 'y.db'}")
        short.put("digest-4", _login_row(4, expires_in=timedelta(hours=1)), short.generation)
        time.sleep(0.1)
        assert short.get("digest-4", now()) is None  # past the cache's own time
        short.stop()
    finally:
        cache.stop()
