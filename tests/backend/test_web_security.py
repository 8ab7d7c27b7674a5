"""Issue 19, part 8: what a browser, a spreadsheet or a forged header can do to the platform.

Against the real app on SQLite and PostgreSQL: CSV cells that would run as formulas, the client address
behind proxies, login lockouts and the guest throttle, download names, cross-site changes with the
login cookie, scores the page claims, what /health tells strangers, and the security headers.
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.core.csv_safety import guard_cell, unguard_cell
from backend.core.forwarded import TrustedProxies
from backend.main import create_app
from backend.models import LoginAttempt, ObjectModelRow
from backend.services import datasets
from tests.backend.conftest import Api, _truncate, live_slot, make_settings, make_world, register, staff
from tests.backend.test_grasps import metadata, small_cloud, upload
from worker.perception.io import pcd_bytes

FORMULA = '=HYPERLINK("http://x.example/?leak="&A1,"click")'


@contextmanager
def app_client(database_url: str, tmp_path: Path, peer: str = "testclient", **overrides: object) -> Iterator[Api]:
    """The real app with these settings, its requests coming from ``peer``."""
    _truncate(database_url)
    settings = make_settings(database_url, tmp_path, **overrides)
    app = create_app(settings, run_reaper=False)
    with TestClient(app, client=(peer, 50000)) as client:
        client.cookies.clear()
        yield Api(client, settings, app)


def attempt_ips(api: Api) -> list[str]:
    with api.session() as db:
        return [row.ip for row in db.query(LoginAttempt).order_by(LoginAttempt.id)]


# --- a. CSV cells -------------------------------------------------------------------------------

@pytest.mark.parametrize("text", [FORMULA, "+cmd|' /C calc'!A0", "-2+3", "@SUM(A1:A9)", "\tx", "\rx", "'=x", "''-y"])
def test_formula_cells_are_guarded_and_read_back_unchanged(text: str) -> None:
    guarded = guard_cell(text)
    assert isinstance(guarded, str) and guarded.startswith("'") and unguard_cell(guarded) == text


@pytest.mark.parametrize("value", [-3, -0.5, "-3", "-1.5e-3", "0 -1 0", "-0.1 0.2 0.97", "mug", "tässe ☕", ""])
def test_numbers_and_plain_text_are_written_as_they_are(value: object) -> None:
    assert guard_cell(value) == value  # type: ignore[arg-type]
    if isinstance(value, str):
        assert unguard_cell(value) == value


def test_session_log_export_runs_no_formula(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    session_id = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()["session_id"]
    for body in ({"type": "string", "label": FORMULA, "entry": "@SUM(1+1)*cmd|' /C calc'!A0"},
                 {"type": "numeric", "label": "offset", "entry": -2.5}):
        assert api.post(f"/sessions/{session_id}/logs", p, json=body).status_code == 201
    export = api.get(f"/studies/{w.study['id']}/export.csv", w.researcher)
    assert export.status_code == 200
    rows = list(csv.DictReader(io.StringIO(export.text)))
    assert rows[0]["log_label"] == "'" + FORMULA and rows[0]["log_entry"].startswith("'@SUM")
    assert rows[1]["log_entry"] == "-2.5"  # a number the product wrote stays a number
    for row in rows:
        assert not any(cell.startswith(("=", "+", "@", "\t", "\r")) for cell in row.values())
    assert export.headers["content-disposition"] == f'attachment; filename="study-{w.study["id"]}-logs.csv"'


def test_dataset_manifest_guards_labels_and_imports_them_back(api: Api, tmp_path: Path) -> None:
    w = make_world(api)
    p = register(api)
    api.post(f"/appointments/{live_slot(api, w, p)}/begin", p)
    labels = [FORMULA, "-mug", "tässe ☕"]
    for seed, label in enumerate(labels):
        stored = upload(api, w.robot["token"], pcd_bytes(small_cloud(seed=seed)), metadata(raw_label=label))
        assert stored.status_code == 201, stored.text
    export = api.get(f"/studies/{w.study['id']}/dataset.zip", w.researcher)
    assert export.status_code == 200
    folder = tmp_path / "dataset"
    with zipfile.ZipFile(io.BytesIO(export.content)) as archive:
        archive.extractall(folder)
    with (folder / "manifest.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["label"] for r in rows] == ["'" + FORMULA, "'-mug", "tässe ☕"]
    assert [r["raw_label"] for r in rows] == ["'" + FORMULA, "'-mug", "tässe ☕"]
    assert all(r["up"] == "0 0 1" for r in rows)  # the product's own vector is left as numbers

    with api.session() as db:
        report = datasets.import_folder(db, api.app.state.blobs, folder, api.settings)  # type: ignore[attr-defined]
        db.commit()
        assert report.problems == [] and report.imported == 3
        from backend.models import Grasp

        imported = db.query(Grasp).filter(Grasp.source == "import").order_by(Grasp.id).all()
        assert [g.raw_label for g in imported] == labels
        assert imported[0].extra["manifest"]["raw_label"] == FORMULA


# --- b. the client address behind proxies ---------------------------------------------------------

def test_forwarded_for_is_read_from_the_right_past_our_own_proxies() -> None:
    proxies = TrustedProxies(["10.0.0.0/8", "127.0.0.1"])
    assert proxies.client("10.0.0.2", ["6.6.6.6, 203.0.113.9"]) == "203.0.113.9"  # client-sent 6.6.6.6 ignored
    assert proxies.client("10.0.0.2", ["6.6.6.6", "203.0.113.9, 10.0.0.7"]) == "203.0.113.9"  # two proxies
    assert proxies.client("198.51.100.4", ["203.0.113.9"]) == "198.51.100.4"  # not our proxy: the header is ignored
    assert proxies.client("10.0.0.2", []) == "10.0.0.2"
    assert proxies.client("127.0.0.1", ["[2001:db8::1]:4711"]) == "2001:db8::1"
    assert not TrustedProxies([]).trusts("127.0.0.1")


def test_by_default_no_forwarded_address_is_believed(database_url: str, tmp_path: Path) -> None:
    with app_client(database_url, tmp_path, peer="127.0.0.1") as api:
        api.post("/auth/login", json={"email": "x@example.org", "password": "whatever1"},
                 headers={"X-Forwarded-For": "6.6.6.6"})
        assert attempt_ips(api) == ["127.0.0.1"]


def test_a_trusted_proxy_gives_the_rightmost_untrusted_address(database_url: str, tmp_path: Path) -> None:
    with app_client(database_url, tmp_path, peer="10.1.2.3", trusted_proxies=["10.0.0.0/8"]) as api:
        # a client that forges the header only adds addresses on the left of what the proxy appends
        api.post("/auth/login", json={"email": "x@example.org", "password": "whatever1"},
                 headers={"X-Forwarded-For": "6.6.6.6, 203.0.113.9"})
        assert attempt_ips(api) == ["203.0.113.9"]


# --- c. login lockout and the guest throttle --------------------------------------------------------

def test_a_guesser_elsewhere_does_not_lock_the_owner_out(database_url: str, tmp_path: Path) -> None:
    with app_client(database_url, tmp_path, peer="203.0.113.66") as attacker:
        register(attacker, "owner@example.org", "owner-password")
        for _ in range(attacker.settings.login_max_failures_per_account):
            assert attacker.post("/auth/login", json={"email": "owner@example.org",
                                                      "password": "guess-guess"}).status_code == 401
        blocked = attacker.post("/auth/login", json={"email": "owner@example.org", "password": "another-guess"})
        assert blocked.status_code == 429 and 0 < int(blocked.headers["retry-after"]) <= 300
        assert "from this address" in blocked.json()["detail"]
        with TestClient(attacker.app, client=("198.51.100.10", 50000)) as owner:  # type: ignore[arg-type]
            response = owner.post("/api/v1/auth/login", json={"email": "owner@example.org",
                                                              "password": "owner-password"})
        assert response.status_code == 200, response.text


def test_guest_accounts_are_throttled_per_address(database_url: str, tmp_path: Path) -> None:
    with app_client(database_url, tmp_path, peer="203.0.113.5", guest_max_per_ip=3) as api:
        for _ in range(3):
            assert api.post("/auth/guest").status_code == 201
        refused = api.post("/auth/guest")
        assert refused.status_code == 429, refused.text
        assert 0 < int(refused.headers["retry-after"]) <= api.settings.guest_window_seconds
        detail = refused.json()["detail"]
        assert detail.startswith("Too many guest accounts") and "try again in" in detail
        # guests do not count against logins from the address, and another address is not held back
        register(api, "someone@example.org", "someone-pw")
        assert api.post("/auth/login", json={"email": "someone@example.org", "password": "someone-pw"}).status_code == 200
        with TestClient(api.app, client=("198.51.100.7", 50000)) as other:  # type: ignore[arg-type]
            assert other.post("/api/v1/auth/guest").status_code == 201


# --- d. download names ---------------------------------------------------------------------------

@pytest.mark.parametrize("label", ['mug"; filename="evil.exe', "tässe ☕"])
def test_a_label_in_a_download_name_makes_one_safe_filename(api: Api, label: str) -> None:
    w = make_world(api)
    buffer = io.BytesIO()
    np.savez(buffer, points=np.random.default_rng(0).normal(0, 0.05, (50, 3)), colors=np.full((50, 3), 0.5))
    digest = api.app.state.blobs.put(buffer.getvalue())  # type: ignore[attr-defined]
    with api.session() as db:
        row = ObjectModelRow(study_id=w.study["id"], label=label, blob_sha256=digest, points=50, views=[], grasps=[])
        db.add(row)
        db.commit()
        model_id = row.id
    response = api.get(f"/models/{model_id}/cloud.ply", w.researcher)
    assert response.status_code == 200, response.text
    value = response.headers["content-disposition"]
    assert value.isascii() and value.count("filename=") == 1 and value.count("filename*=") == 1
    assert value.startswith(f'attachment; filename="model-{model_id}.ply"; filename*=UTF-8\'\'')
    from urllib.parse import unquote

    assert unquote(value.split("filename*=UTF-8''", 1)[1]) == f"model-{model_id}-{label}.ply"


# --- e. cross-site changes with the login cookie ---------------------------------------------------

def test_a_change_with_the_cookie_from_another_site_is_refused(api: Api) -> None:
    w = make_world(api)
    p = register(api, "c@example.org", "cookie-password")
    session_id = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()["session_id"]
    api.post("/auth/login", json={"email": "c@example.org", "password": "cookie-password"})  # the jar has it now
    body = {"type": "string", "label": "note", "entry": "hello"}

    evil = api.post(f"/sessions/{session_id}/logs", json=body, headers={"Origin": "https://evil.example"})
    assert evil.status_code == 403 and "another web site" in evil.json()["detail"]
    sibling = api.post(f"/sessions/{session_id}/logs", json=body, headers={"Origin": "http://testserver:8080"})
    assert sibling.status_code == 403  # same site, another port: SameSite=Lax would let it through
    assert api.post(f"/sessions/{session_id}/logs", json=body, headers={"Origin": "null"}).status_code == 403
    referer = api.post(f"/sessions/{session_id}/logs", json=body, headers={"Referer": "https://evil.example/page"})
    assert referer.status_code == 403
    logout = api.post("/auth/logout", headers={"Origin": "https://evil.example"})
    assert logout.status_code == 403 and "another web site" in logout.json()["detail"]

    assert api.post(f"/sessions/{session_id}/logs", json=body, headers={"Origin": "http://testserver"}).status_code == 201
    assert api.post(f"/sessions/{session_id}/logs", json=body,
                    headers={"Referer": "http://testserver/#/session"}).status_code == 201
    assert api.post(f"/sessions/{session_id}/logs", json=body).status_code == 201  # no browser: no Origin at all
    # a bearer token carries no ambient credential: any origin may use it (bridges, scripts)
    api.client.cookies.clear()
    assert api.post(f"/sessions/{session_id}/logs", p, json=body,
                    headers={"Origin": "https://evil.example"}).status_code == 201
    # reads are not changes
    assert api.get(f"/sessions/{session_id}", p, headers={"Origin": "https://evil.example"}).status_code == 200


def test_configured_origins_may_send_changes(database_url: str, tmp_path: Path) -> None:
    with app_client(database_url, tmp_path, allowed_origins="http://localhost:5173") as api:
        api.post("/auth/guest")  # the cookie jar now holds a guest login
        assert api.client.cookies
        ok = api.post("/auth/logout", headers={"Origin": "http://localhost:5173"})
        assert ok.status_code == 200, ok.text
        api.post("/auth/guest")
        assert api.post("/auth/logout", headers={"Origin": "http://localhost:5174"}).status_code == 403


# --- f. scores come from the robot -------------------------------------------------------------------

def test_a_score_the_page_claims_changes_nothing(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    session_id = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()["session_id"]
    claimed = api.post(f"/sessions/{session_id}/logs", p, json={"type": "score", "label": "bonus", "entry": 1_000_000})
    assert claimed.status_code == 201  # kept as a log entry, for the export
    assert api.get(f"/sessions/{session_id}", p).json()["score"] == 0
    assert upload(api, w.robot["token"], pcd_bytes(small_cloud()), metadata(placement_hit=True)).status_code == 201
    assert api.get(f"/sessions/{session_id}", p).json()["score"] == (
        api.settings.points_per_grasp + api.settings.points_per_placement_hit)
    logs = api.get(f"/sessions/{session_id}/logs", p).json()
    assert [(entry["type"], float(entry["entry"])) for entry in logs] == [("score", 1_000_000.0)]


# --- g. /health -----------------------------------------------------------------------------------

def test_health_tells_strangers_the_outcome_only(api: Api) -> None:
    admin = staff(api, "admin")
    api.post("/robots", admin, json={"name": "secret-pr2", "kind": "sim", "bridge_url": "ws://127.0.0.1:9"})
    assert api.get("/health").json() == {"status": "ok"}
    anonymous = api.get("/health?deep=true")
    assert anonymous.json() == {"status": "not ready"}  # the robot never sent a heartbeat
    assert anonymous.status_code == 503 and anonymous.headers["retry-after"]
    full = api.get("/health?deep=true", admin).json()
    assert full["robots"][0]["name"] == "secret-pr2" and full["database"]["revision"]
    assert api.get("/health?deep=true&robots=false").json() == {"status": "ready"}


# --- h. security headers ----------------------------------------------------------------------------

def test_every_answer_carries_the_security_headers(database_url: str, tmp_path: Path) -> None:
    dist = tmp_path / "no-frontend"  # where make_settings points the app
    (dist / "assets").mkdir(parents=True)
    (dist / "index.html").write_text("<!doctype html><title>CrowdGrasp</title>")
    (dist / "assets" / "main.js").write_text("console.log(1)")
    with app_client(database_url, tmp_path) as api:
        for path in ("/", "/assets/main.js", "/api/v1/health", "/api/v1/studies", "/api/v1/nowhere", "/docs"):
            response = api.client.get(path)
            headers = response.headers
            assert "frame-ancestors 'none'" in headers["content-security-policy"], path
            assert headers["x-frame-options"] == "DENY" and headers["x-content-type-options"] == "nosniff", path
            assert headers["referrer-policy"] == "strict-origin-when-cross-origin", path
            assert "strict-transport-security" not in headers, path  # plain HTTP
        app_csp = api.client.get("/").headers["content-security-policy"]
        assert "script-src 'self' 'wasm-unsafe-eval';" in app_csp and "connect-src 'self' ws: wss:" in app_csp
        assert "cdn.jsdelivr.net" in api.client.get("/docs").headers["content-security-policy"]
        refused = api.post("/auth/login", content=b"x" * 10, headers={"content-type": "application/json"})
        assert refused.headers["x-frame-options"] == "DENY"  # errors too


def test_hsts_only_over_https(database_url: str, tmp_path: Path) -> None:
    with app_client(database_url, tmp_path, peer="127.0.0.1", trusted_proxies="127.0.0.1") as api:
        secure = api.client.get("/api/v1/health", headers={"X-Forwarded-Proto": "https"})
        assert secure.headers["strict-transport-security"] == "max-age=31536000; includeSubDomains"
        assert "strict-transport-security" not in api.client.get("/api/v1/health").headers
    with app_client(database_url, tmp_path, peer="203.0.113.1", trusted_proxies="127.0.0.1") as api:
        forged = api.client.get("/api/v1/health", headers={"X-Forwarded-Proto": "https"})
        assert "strict-transport-security" not in forged.headers  # not from our proxy


def test_json_is_unchanged_by_the_headers(api: Api) -> None:
    assert json.loads(api.get("/health").content) == {"status": "ok"}
