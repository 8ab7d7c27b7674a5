"""Accounts and roles: register, log in (cookie and bearer), log out, rate limits, role checks."""

from __future__ import annotations

from backend.models import User
from tests.backend.conftest import Api, register, staff, table_counts


def test_register_login_me_logout_with_bearer(api: Api) -> None:
    token = register(api, "alice@example.org", "correct horse")
    me = api.get("/users/me", token)
    assert me.status_code == 200
    assert me.json()["email"] == "alice@example.org" and me.json()["role"] == "participant"

    login = api.post("/auth/login", json={"email": "ALICE@example.org", "password": "correct horse"})
    assert login.status_code == 200
    second = login.json()["access_token"]
    assert second != token
    assert api.post("/auth/logout", second).status_code == 200
    assert api.get("/users/me", second).status_code == 401
    assert api.get("/users/me", token).status_code == 200  # other logins stay valid


def test_login_sets_httponly_samesite_cookie_that_authenticates(api: Api) -> None:
    register(api, "bob@example.org", "bob-password")
    response = api.post("/auth/login", json={"email": "bob@example.org", "password": "bob-password"})
    cookie = response.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=lax" in cookie and "crowdgrasp_session=" in cookie
    assert api.get("/users/me").status_code == 200  # the client's cookie jar carries it
    api.post("/auth/logout")
    assert api.get("/users/me").status_code == 401


def test_passwords_are_stored_with_argon2(api: Api) -> None:
    register(api, "carol@example.org", "carol-password")
    with api.session() as db:
        user = db.query(User).filter_by(email="carol@example.org").one()
        assert user.password_hash.startswith("$argon2id$")
        assert "carol-password" not in user.password_hash


def test_wrong_password_and_unknown_email_get_the_same_401(api: Api) -> None:
    register(api, "dave@example.org", "dave-password")
    wrong = api.post("/auth/login", json={"email": "dave@example.org", "password": "nope-nope"})
    unknown = api.post("/auth/login", json={"email": "nobody@example.org", "password": "nope-nope"})
    assert wrong.status_code == unknown.status_code == 401
    assert wrong.json() == unknown.json() == {"detail": "wrong email or password"}


def test_login_rate_limited_per_account(api: Api) -> None:
    register(api, "erin@example.org", "erin-password")
    for _ in range(api.settings.login_max_failures_per_account):
        assert api.post("/auth/login", json={"email": "erin@example.org", "password": "bad-guess"}).status_code == 401
    blocked = api.post("/auth/login", json={"email": "erin@example.org", "password": "erin-password"})
    assert blocked.status_code == 429
    assert "erin@example.org" in blocked.json()["detail"] and blocked.headers["retry-after"]
    # another account from the same address is not locked out by erin's failures
    register(api, "frank@example.org", "frank-password")
    assert api.post("/auth/login", json={"email": "frank@example.org", "password": "frank-password"}).status_code == 200


def test_login_rate_limited_per_ip(api: Api) -> None:
    limit = api.settings.login_max_attempts_per_ip
    for i in range(limit):
        api.post("/auth/login", json={"email": f"spray{i}@example.org", "password": "whatever1"})
    blocked = api.post("/auth/login", json={"email": "other@example.org", "password": "whatever1"})
    assert blocked.status_code == 429 and "address" in blocked.json()["detail"]


def test_duplicate_registration_is_409_and_changes_nothing(api: Api) -> None:
    register(api, "gina@example.org", "gina-password")
    before = table_counts(api)
    again = api.post("/auth/register", json={"email": "Gina@example.org", "password": "another-pw"})
    assert again.status_code == 409 and "gina@example.org" in again.json()["detail"]
    assert table_counts(api) == before


def test_register_validation_errors_name_the_field(api: Api) -> None:
    short = api.post("/auth/register", json={"email": "h@example.org", "password": "short"})
    assert short.status_code == 422 and short.json()["detail"][0]["loc"][-1] == "password"
    bad_email = api.post("/auth/register", json={"email": "not-an-email", "password": "long-enough"})
    assert bad_email.status_code == 422 and bad_email.json()["detail"][0]["loc"][-1] == "email"
    malformed = api.client.post("/api/v1/auth/register", content=b"{not json",
                                headers={"content-type": "application/json"})
    assert malformed.status_code == 422 and malformed.json()["detail"][0]["type"] == "json_invalid"
    wrong_type = api.post("/auth/register", json={"email": "i@example.org", "password": 12345678})
    assert wrong_type.status_code == 422


def test_participant_cannot_call_researcher_or_admin_endpoints(api: Api) -> None:
    token = register(api)
    me = api.get("/users/me", token).json()
    before = table_counts(api)
    assert api.post("/studies", token, json={"name": "x", "start_date": "2030-01-01T00:00:00Z",
                                             "end_date": "2030-02-01T00:00:00Z"}).status_code == 403
    assert api.get("/users", token).status_code == 403
    assert api.patch(f"/users/{me['id']}", token, json={"role": "admin"}).status_code == 403
    assert api.patch("/users/me", token, json={"role": "admin"}).status_code == 403
    assert api.post("/robots", token, json={"name": "r", "kind": "sim", "bridge_url": "ws://x:1"}).status_code == 403
    assert table_counts(api) == before
    assert api.get("/users/me", token).json()["role"] == "participant"


def test_admin_changes_roles_but_not_their_own(api: Api) -> None:
    admin = staff(api, "admin")
    token = register(api)
    user_id = api.get("/users/me", token).json()["id"]
    promoted = api.patch(f"/users/{user_id}", admin, json={"role": "researcher"})
    assert promoted.status_code == 200 and promoted.json()["role"] == "researcher"
    assert api.get("/studies", token).status_code == 200
    admin_id = api.get("/users/me", admin).json()["id"]
    assert api.patch(f"/users/{admin_id}", admin, json={"role": "participant"}).status_code == 409
    assert api.patch("/users/99999", admin, json={"role": "admin"}).status_code == 404
    deactivated = api.patch(f"/users/{user_id}", admin, json={"is_active": False})
    assert deactivated.status_code == 200
    assert api.get("/users/me", token).status_code == 403


def test_guest_accounts_are_anonymous_participants(api: Api) -> None:
    guest = api.post("/auth/guest")
    assert guest.status_code == 201
    body = guest.json()
    assert body["user"]["is_anonymous"] and body["user"]["role"] == "participant" and body["user"]["email"] is None


def test_unknown_ids_and_absurd_ids_are_404_or_422(api: Api) -> None:
    admin = staff(api, "admin")
    assert api.get("/robots/424242", admin).status_code == 404
    assert api.get("/robots/99999999999999999999", admin).status_code == 422
    assert api.get("/robots/abc", admin).status_code == 422
    assert api.get("/no/such/endpoint").status_code == 404
