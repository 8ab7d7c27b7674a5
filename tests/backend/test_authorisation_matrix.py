"""Every route of the OpenAPI spec, called as every kind of caller, answers as its line in the declared
policy table (``backend.api.policy``) says.

Each route is called on one study's rows (its study, session, grasp, object, model, job...) by the nine
callers of the table. A caller the policy lets in must get past the access checks (any answer but
401, 403 or 404: an empty body then is a 422, a finished job a 409...); every other caller is refused,
before its body is looked at:
- no login: 401;
- another researcher, on a study's rows, and another participant or robot, on someone else's rows:
  404, in the same words as for an id that does not exist;
- anyone else (a participant on a staff route, a member on an owner's route): 401, 403 or 404.
A route of the spec without a line in the table, or a line without a route, fails.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from backend.api import policy
from backend.main import create_app
from backend.models import CanonicalObject, SessionGrant
from tests.backend.conftest import Api, fresh_database, make_condition, make_robot, make_settings, make_study, now
from tests.backend.test_dashboard_api import account
from tests.backend.test_ownership import CLOUD, _insert_rows

REFUSED = {401, 403, 404}
UNKNOWN_ID = 2_000_000_000
# Routes whose body names the study: the matrix sends the study's id (other fields missing: a 422 once
# the caller is let in).
STUDY_IN_BODY = {("POST", "/model-builds"), ("POST", "/evaluations"), ("POST", "/merge-classifiers"),
                 ("POST", "/objects")}
# An allowed caller's own state may be missing: 404 here says "you are not in its queue" or "no
# session is live on your robot", about the caller, not about whether the rows exist.
ALLOWED_404 = {("GET", "/studies/{study_id}/queue/me"), ("DELETE", "/studies/{study_id}/queue/me"),
               ("GET", "/robot/session")}


@pytest.fixture(scope="module")
def matrix_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    # The policy does not depend on the database: one SQLite database keeps the whole matrix quick.
    with fresh_database("sqlite", tmp_path_factory, "matrix") as url:
        settings = make_settings(url, tmp_path_factory.mktemp("matrix-data"))
        app = create_app(settings, run_reaper=False)
        with TestClient(app) as client:
            client.cookies.clear()
            yield Api(client, settings, app)


@dataclass
class World:
    """One study's rows and a token for each caller of the policy table."""

    tokens: dict[str, str | None]
    ids: dict[str, Any]


def build_world(api: Api) -> World:
    tag = uuid.uuid4().hex[:8]
    tokens: dict[str, str | None] = {policy.ANONYMOUS: None}
    for caller, role in ((policy.OWNER, "researcher"), (policy.MEMBER, "researcher"),
                         (policy.OTHER_RESEARCHER, "researcher"), (policy.ADMIN, "admin"),
                         (policy.PARTICIPANT, "participant"), (policy.OTHER_PARTICIPANT, "participant")):
        tokens[caller] = account(api, role, f"{caller.replace(' ', '-')}-{tag}@example.org")
    robot = make_robot(api, tokens[policy.ADMIN] or "", name=f"pr2-{tag}")
    other_robot = make_robot(api, tokens[policy.ADMIN] or "", name=f"pr2-other-{tag}")
    tokens[policy.ROBOT], tokens[policy.OTHER_ROBOT] = robot["token"], other_robot["token"]
    study = make_study(api, tokens[policy.OWNER] or "", name=f"Matrix {tag}")
    condition = make_condition(api, tokens[policy.OWNER] or "", study["id"], robot["id"])
    member_id = api.get("/users/me", tokens[policy.MEMBER]).json()["id"]
    participant_id = api.get("/users/me", tokens[policy.PARTICIPANT]).json()["id"]
    added = api.post(f"/studies/{study['id']}/members", tokens[policy.OWNER], json={"email": f"member-{tag}@example.org"})
    assert added.status_code == 201, added.text
    sha = api.app.state.blobs.put(CLOUD.read_bytes())  # type: ignore[attr-defined]
    rows = _insert_rows(api, study["id"], condition["id"], robot["id"], participant_id, sha)
    rand = f"rand-{tag}"
    with api.session() as db:
        obj = CanonicalObject(study_id=study["id"], name="cookie tin", aliases=["tin"])
        db.add_all([obj, SessionGrant(rand=rand, session_id=rows.session, robot_id=robot["id"])])
        db.commit()
        object_id = obj.id
    return World(tokens, {
        "study_id": study["id"], "user_id": member_id, "robot_id": robot["id"], "rand": rand,
        "condition_id": condition["id"], "slot_id": rows.slot, "appointment_id": rows.appointment,
        "session_id": rows.session, "grasp_id": rows.grasp, "object_id": object_id, "model_id": rows.model,
        "candidate_id": rows.candidate, "classifier_id": rows.classifier, "job_id": rows.build_job,
    })


def spec_routes(api: Api) -> list[tuple[str, str, bool]]:
    """(method, path, streams) of every operation in the OpenAPI spec."""
    spec = api.client.get("/api/v1/openapi.json").json()
    routes = []
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            content = operation.get("responses", {}).get("200", {}).get("content", {})
            routes.append((method.upper(), path, "text/event-stream" in content))
    return routes


def test_every_route_of_the_spec_has_a_policy_line_and_every_line_a_route(matrix_api: Api) -> None:
    declared = {(m, policy.API + p) for m, p in policy.POLICIES}
    spec = {(m, p) for m, p, _ in spec_routes(matrix_api)}
    assert not spec - declared, f"routes without a line in backend/api/policy.py: {sorted(spec - declared)}"
    assert not declared - spec, f"policy lines without a route: {sorted(declared - spec)}"


def test_docs_who_column_is_the_policy_table() -> None:
    docs = (Path(__file__).resolve().parents[2] / "docs" / "api.md").read_text()
    assert policy.markdown_table() in docs, "docs/api.md's route table is stale: python -m backend.api.policy"


def _call(api: Api, world: World, method: str, path: str, caller: str, ids: dict[str, Any] | None = None) -> Any:
    filled = re.sub(r"\{(\w+)\}", lambda m: str((ids or world.ids)[m.group(1)]), path)
    if "/evaluations/" in path:
        filled = filled.replace(f"/evaluations/{world.ids['job_id']}", f"/evaluations/{_evaluation_id(api, world)}")
    token = world.tokens[caller]
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    body: dict[str, Any] | None = {} if method in ("POST", "PUT", "PATCH") else None
    if (method, path.removeprefix(policy.API)) in STUDY_IN_BODY:
        body = {"study_id": world.ids["study_id"], **({"name": "tin"} if path.endswith("/objects") else {})}
    api.client.cookies.clear()  # a login or guest answer sets a cookie: each call is only its caller
    return api.client.request(method, filled, json=body, headers=headers)


def _evaluation_id(api: Api, world: World) -> int:
    return int(world.ids["job_id"]) + 1  # _insert_rows adds the evaluation job right after the build job


def _expected_refusal(route_policy: policy.Policy, caller: str) -> set[int]:
    allowed = route_policy.allowed
    if caller == policy.ANONYMOUS:
        return {401}
    if caller == policy.OTHER_RESEARCHER and (policy.OWNER in allowed or policy.MEMBER in allowed):
        return {404}  # a study's rows: as if they did not exist
    if caller == policy.OTHER_PARTICIPANT and policy.PARTICIPANT in allowed and route_policy.rows_of_one:
        return {404}  # another participant's rows
    if caller == policy.OTHER_ROBOT and policy.ROBOT in allowed:
        return {404}  # another robot's rows
    return REFUSED


ROUTE_CASES = sorted(policy.POLICIES, key=lambda mp: (mp[1], mp[0]))


@pytest.mark.parametrize(("method", "path"), ROUTE_CASES, ids=[f"{m} {p}" for m, p in ROUTE_CASES])
def test_route_answers_each_caller_as_declared(matrix_api: Api, method: str, path: str) -> None:
    route_policy = policy.POLICIES[(method, path)]
    full = policy.API + path
    streams = {(m, p): s for m, p, s in spec_routes(matrix_api)}.get((method, full), False)
    world = build_world(matrix_api)
    wrong: list[str] = []
    for caller in policy.CALLERS:
        if caller in route_policy.allowed:
            continue
        answer = _call(matrix_api, world, method, full, caller)
        expected = _expected_refusal(route_policy, caller)
        if answer.status_code not in expected:
            wrong.append(f"{caller}: {answer.status_code} (expected {sorted(expected)}) {answer.text[:160]}")
        elif answer.status_code == 404 and "{" in path:
            # the same words as for an id that does not exist
            unknown = _call(matrix_api, world, method, full, caller, {k: UNKNOWN_ID for k in world.ids} | {"rand": "x" * 20})
            same = answer.json()["detail"].replace(str(UNKNOWN_ID), "#")
            if unknown.status_code == 404 and re.sub(r"\d+", "#", same) != re.sub(r"\d+", "#", unknown.json()["detail"]):
                wrong.append(f"{caller}: 404 {answer.json()['detail']!r} differs from an unknown id's "
                             f"{unknown.json()['detail']!r}")
    if not streams:  # an event stream never ends: only its refusals are checked here
        for caller in route_policy.allowed:
            # a fresh world each: an allowed change (a deletion, an end) must not decide the next caller's answer
            fresh = world if method == "GET" else build_world(matrix_api)
            answer = _call(matrix_api, fresh, method, full, caller)
            refused = REFUSED - ({404} if (method, path) in ALLOWED_404 else set())
            if answer.status_code in refused or answer.status_code >= 500:
                wrong.append(f"{caller} (allowed): {answer.status_code} {answer.text[:160]}")
    assert not wrong, f"{method} {full} ({route_policy.who}):\n" + "\n".join(wrong)


def test_the_world_is_live(matrix_api: Api) -> None:
    """The rows the matrix calls on are what the policy speaks of: a live session of the participant."""
    world = build_world(matrix_api)
    session = matrix_api.get(f"/sessions/{world.ids['session_id']}", world.tokens[policy.PARTICIPANT]).json()
    assert session["status"] == "live" and session["ends_at"] > (now() - timedelta(minutes=1)).isoformat()
