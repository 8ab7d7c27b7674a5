"""Property-based fuzzing of every operation in the OpenAPI spec: whatever is sent, never a 5xx.

Runs on SQLite and PostgreSQL (PostgreSQL is the stricter: NUL bytes, integer overflow), as an
admin (so the checks get past authorisation) with a little data in place so ids resolve.
"""

from __future__ import annotations

from datetime import timedelta

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from backend.models import User
from backend.services import accounts
from tests.backend.conftest import Api, iso, live_slot, make_world, now, register

pytestmark = pytest.mark.slow


@pytest.fixture
def seeded(api: Api) -> Api:
    w = make_world(api, on_the_fly_allowed=True)
    api.post(f"/studies/{w.study['id']}/slots", w.researcher,
             json={"condition_id": w.condition["id"], "starts": [iso(now() + timedelta(hours=2))]})
    p = register(api)
    api.post(f"/appointments/{live_slot(api, w, p)}/begin", p)
    api.post("/objects", w.researcher, json={"name": "cup", "study_id": w.study["id"]})
    return api


@pytest.fixture
def api_schema(seeded: Api):  # noqa: ANN201
    schema = schemathesis.openapi.from_asgi("/api/v1/openapi.json", seeded.app)
    schema.seeded = seeded  # type: ignore[attr-defined]
    return schema


lazy = schemathesis.pytest.from_fixture("api_schema")


@lazy.parametrize()
@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors(case: schemathesis.Case, seeded: Api) -> None:
    if case.path.endswith("/queue/events") or case.path.endswith("/health"):
        return  # an endless stream, and a probe that waits for workers: both have their own tests
    with seeded.session() as db:
        admin = db.query(User).filter(User.role == "admin").first()
        token, _ = accounts.issue_login_token(db, admin, seeded.settings)  # fresh: a fuzzed logout may revoke one
        db.commit()
    headers = dict(case.headers or {})
    headers.setdefault("Authorization", f"Bearer {token}")
    response = case.call(headers=headers)
    assert response.status_code < 500, f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:500]}"
    if response.status_code >= 400:
        assert "detail" in response.json(), response.text
