"""Ownership: a study belongs to its owner and the members the owner adds; researchers see and change
only those studies and their data, admins all, participants none of the staff endpoints. Rows of no
study are every researcher's; work over every study at once is admin-only.

One world is built per database (its own, so no other module's truncation runs in between), then each
rule is a parametrised case against it: reads are checked for every role, listings for leaks.
"""

from __future__ import annotations

import hashlib
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.main import create_app
from backend.models import (
    Appointment,
    AppointmentStatus,
    Grasp,
    Job,
    JobKind,
    MergeCandidate,
    MergeClassifierRow,
    ObjectModelRow,
    RobotSession,
    SessionStatus,
    Slot,
)
from tests.backend.conftest import Api, fresh_database, make_condition, make_robot, make_settings, make_study, now
from tests.backend.test_dashboard_api import account
from tests.conftest import REALDATA

CLOUD = REALDATA / "mosd_dev" / "clouds" / "cookie_tin_00.pcd"
EYE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def own_database(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with fresh_database(request.param, tmp_path_factory, "owner") as url:
        yield url


@dataclass
class Rows:
    """One study's rows (or, for key None, the rows of no study)."""

    study: int | None = None
    condition: int | None = None
    slot: int | None = None
    appointment: int | None = None
    session: int | None = None
    grasp: int = 0
    model: int = 0
    candidate: int = 0
    classifier: int = 0
    build_job: int = 0
    evaluation: int = 0


@dataclass
class OwnedWorld:
    api: Api
    tokens: dict[str, str]
    emails: dict[str, str]
    rows: dict[str, Rows] = field(default_factory=dict)  # "mine" (owner's study), "theirs", "none"


def _insert_rows(api: Api, study_id: int | None, condition_id: int | None, robot_id: int, user_id: int,
                 cloud_sha: str) -> Rows:
    rows = Rows(study=study_id, condition=condition_id)
    with api.session() as db:
        session_id = None
        if study_id is not None and condition_id is not None:
            slot = Slot(condition_id=condition_id, study_id=study_id, robot_id=robot_id,
                        start=now() - timedelta(minutes=1), end=now() + timedelta(minutes=9))
            db.add(slot)
            db.flush()
            appointment = Appointment(slot_id=slot.id, study_id=study_id, user_id=user_id,
                                      status=AppointmentStatus.active, slot_claim=slot.id)
            db.add(appointment)
            db.flush()
            session = RobotSession(appointment_id=appointment.id, study_id=study_id, condition_id=condition_id,
                                   robot_id=robot_id, user_id=user_id, status=SessionStatus.live,
                                   started_at=now() - timedelta(minutes=1), ends_at=slot.end)
            db.add(session)
            db.flush()
            rows.slot, rows.appointment, rows.session = slot.id, appointment.id, session.id
            session_id = session.id
        grasp = Grasp(session_id=session_id, study_id=study_id, robot_id=robot_id if study_id else None,
                      source="robot" if study_id else "import", captured_at=now(), raw_label="cookie tin",
                      cloud_sha256=cloud_sha, cloud_format="pcd", cloud_points=100, cloud_has_color=True,
                      gripper_pose={"frame": "base_link", "position": [0, 0, 0], "orientation": [0, 0, 0, 1]},
                      finger_forces={}, success=True, extra={})
        model = ObjectModelRow(study_id=study_id, label="cookie tin", blob_sha256="0" * 64, points=10, views=[],
                               grasps=[{"attempts": 2, "successes": 1}, {"attempts": 1, "successes": 1}])
        candidate = MergeCandidate(study_id=study_id, label="cookie tin", base_view_ids=[], base_transforms=[],
                                   target_view_ids=[], target_transforms=[], transformation=EYE,
                                   registration="upright", metrics={}, p_success=0.5, accept_threshold=0.5,
                                   accepted=True)
        classifier = MergeClassifierRow(blob_sha256="0" * 64, version=1, accept_threshold=0.5, n_pairs=1,
                                        n_verdicts=1, study_id=study_id)
        build = Job(kind=JobKind.model_build, params={"study_id": study_id})
        evaluation = Job(kind=JobKind.evaluation, params={"study_id": study_id})
        db.add_all([grasp, model, candidate, classifier, build, evaluation])
        db.commit()
        rows.grasp, rows.model, rows.candidate, rows.classifier = grasp.id, model.id, candidate.id, classifier.id
        rows.build_job, rows.evaluation = build.id, evaluation.id
    return rows


@pytest.fixture(scope="module")
def world(own_database: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[OwnedWorld]:
    settings = make_settings(own_database, tmp_path_factory.mktemp("ownership-data"))
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as client:
        client.cookies.clear()
        api = Api(client, settings, app)
        emails = {role: f"{role}-{uuid.uuid4().hex[:6]}@example.org" for role in ("owner", "member", "other", "admin")}
        tokens = {role: account(api, "admin" if role == "admin" else "researcher", emails[role]) for role in emails}
        emails["participant"] = "stranger@example.org"
        tokens["participant"] = account(api, email=emails["participant"])
        doer = account(api, email="doer@example.org")
        doer_id = api.get("/users/me", doer).json()["id"]
        robot = make_robot(api, tokens["admin"])
        mine = make_study(api, tokens["owner"], name="Mine")
        theirs = make_study(api, tokens["other"], name="Theirs")
        mine_condition = make_condition(api, tokens["owner"], mine["id"], robot["id"])
        theirs_condition = make_condition(api, tokens["other"], theirs["id"], robot["id"])
        added = api.post(f"/studies/{mine['id']}/members", tokens["owner"], json={"email": emails["member"]})
        assert added.status_code == 201, added.text
        sha = app.state.blobs.put(CLOUD.read_bytes())
        assert sha == hashlib.sha256(CLOUD.read_bytes()).hexdigest()
        owned = OwnedWorld(api, tokens, emails)
        owned.rows["mine"] = _insert_rows(api, mine["id"], mine_condition["id"], robot["id"], doer_id, sha)
        owned.rows["theirs"] = _insert_rows(api, theirs["id"], theirs_condition["id"], robot["id"], doer_id, sha)
        owned.rows["none"] = _insert_rows(api, None, None, robot["id"], doer_id, sha)
        yield owned


# --- listings never leak another study's rows --------------------------------------------------------

def _ids(body: object) -> set[int]:
    items = body["items"] if isinstance(body, dict) else body
    return {item["id"] for item in items}


# (path, which Rows field the listed ids are, whether rows of no study are listed too)
LISTINGS = [
    ("/studies?include_past=true", "study", False),
    ("/grasps?limit=1000", "grasp", True),
    ("/sessions?all_users=true", "session", False),
    ("/sessions?status=live", "session", False),
    ("/appointments?all_users=true", "appointment", False),
    ("/models", "model", True),
    ("/merges?limit=500", "candidate", True),
    ("/merge-classifiers", "classifier", True),
]


@pytest.mark.parametrize(("path", "column", "with_unowned"), LISTINGS, ids=[p for p, _, _ in LISTINGS])
def test_listings_show_only_the_callers_studies(world: OwnedWorld, path: str, column: str, with_unowned: bool) -> None:
    expected = {
        "owner": {"mine"}, "member": {"mine"}, "other": {"theirs"}, "admin": {"mine", "theirs"},
    }
    for role, keys in expected.items():
        if with_unowned:
            keys = keys | {"none"}
        want = {getattr(world.rows[k], column) for k in keys}
        hidden = {getattr(world.rows[k], column) for k in ("mine", "theirs", "none")} - want
        response = world.api.get(path, world.tokens[role])
        assert response.status_code == 200, (role, response.text)
        got = _ids(response.json())
        assert want <= got and not got & hidden, f"{role} on {path}: listed {sorted(got)}, expected {sorted(want)}"


def test_listing_filters_cannot_reach_another_study(world: OwnedWorld) -> None:
    theirs = world.rows["theirs"].study
    for path in (f"/grasps?study_id={theirs}", f"/sessions?status=live&study_id={theirs}",
                 f"/models?study_id={theirs}", f"/merges?study_id={theirs}"):
        body = world.api.get(path, world.tokens["owner"]).json()
        assert _ids(body) == set(), path


# --- one study's rows: who may read them -------------------------------------------------------------

def _paths(r: Rows) -> list[str]:
    return [
        f"/studies/{r.study}/members", f"/studies/{r.study}/queue", f"/studies/{r.study}/export.csv",
        f"/studies/{r.study}/dataset.zip", f"/sessions/{r.session}", f"/sessions/{r.session}/logs",
        f"/appointments/{r.appointment}", f"/grasps/{r.grasp}", f"/grasps/{r.grasp}/cloud.pcd",
        f"/grasps/{r.grasp}/cloud.ply", f"/models/{r.model}", f"/merges/{r.candidate}", f"/jobs/{r.build_job}",
        f"/evaluations/{r.evaluation}",
    ]


READ_CASES = [(i, role) for i in range(14) for role in ("owner", "member", "other", "admin", "participant")]


@pytest.mark.parametrize(("index", "role"), READ_CASES, ids=[f"{i}-{role}" for i, role in READ_CASES])
def test_reading_a_studys_rows(world: OwnedWorld, index: int, role: str) -> None:
    path = _paths(world.rows["mine"])[index]
    response = world.api.get(path, world.tokens[role])
    if role in ("owner", "member", "admin"):
        assert response.status_code == 200, (path, role, response.text)
    else:
        # another researcher: as if it did not exist; a participant: refused for the role, or not theirs
        assert response.status_code == (404 if role == "other" else 403) or (
            role == "participant" and response.status_code == 404), (path, role, response.text)
        assert "detail" in response.json()


@pytest.mark.parametrize("role", ["owner", "member", "other", "admin"])
def test_rows_of_no_study_are_every_researchers(world: OwnedWorld, role: str) -> None:
    r = world.rows["none"]
    for path in (f"/grasps/{r.grasp}", f"/models/{r.model}", f"/merges/{r.candidate}", f"/jobs/{r.build_job}"):
        assert world.api.get(path, world.tokens[role]).status_code == 200, (path, role)
    assert world.api.get(f"/grasps/{r.grasp}", world.tokens["participant"]).status_code == 404


def test_a_trained_classifier_is_its_studys(world: OwnedWorld) -> None:
    path = f"/merge-classifiers/{world.rows['mine'].classifier}"
    assert world.api.get(path, world.tokens["other"]).status_code == 404
    assert world.api.get(path, world.tokens["participant"]).status_code == 403
    # The member gets past the access check; this row's classifier file was never stored.
    assert world.api.get(path, world.tokens["member"]).status_code == 409
    assert world.api.post(f"{path}/activate", world.tokens["other"]).status_code == 404


# --- participants read what taking part needs, and no staff detail ----------------------------------

def test_participants_read_studies_slots_without_who_booked(world: OwnedWorld) -> None:
    study = world.rows["mine"].study
    p = world.tokens["participant"]
    assert world.api.get(f"/studies/{study}", p).json()["can_edit"] is False
    assert world.api.get(f"/studies/{study}/conditions", p).status_code == 200
    slots = world.api.get(f"/studies/{study}/slots", p).json()
    assert slots and all(s["bookings"] is None for s in slots)
    staff_view = world.api.get(f"/studies/{study}/slots", world.tokens["member"]).json()
    assert [b["email"] for b in staff_view[0]["bookings"]] == ["doer@example.org"]
    assert world.api.get(f"/studies/{study}", world.tokens["other"]).status_code == 404
    assert world.api.get(f"/studies/{study}/slots", world.tokens["other"]).status_code == 404
    # the wanted names are for the study's participants, not for any signed-up account
    assert world.api.get(f"/studies/{study}/wanted", p).status_code == 403
    assert world.api.get(f"/studies/{study}/wanted", world.tokens["other"]).status_code == 404
    assert world.api.get(f"/studies/{study}/conditions", world.tokens["other"]).status_code == 404


def test_study_out_says_who_may_edit_and_manage(world: OwnedWorld) -> None:
    study = world.rows["mine"].study
    as_owner = world.api.get(f"/studies/{study}", world.tokens["owner"]).json()
    as_member = world.api.get(f"/studies/{study}", world.tokens["member"]).json()
    assert as_owner["owner_id"] is not None and as_owner["can_edit"] and as_owner["can_manage_members"]
    assert as_member["can_edit"] and not as_member["can_manage_members"]


# --- changes: only the study's staff; work over every study: admins ----------------------------------

def _changes(r: Rows, role: str) -> list[tuple[str, str, dict | None]]:
    return [
        ("PATCH", f"/studies/{r.study}", {"description": f"edited by {role}"}),
        ("POST", f"/studies/{r.study}/slots?dry_run=true",
         {"condition_id": r.condition, "starts": [(now() + timedelta(days=2)).isoformat()]}),
        ("PATCH", f"/grasps/{r.grasp}", {"success": True}),
        ("PUT", f"/merges/{r.candidate}/verdict", {"merge": True}),
        ("POST", "/evaluations", {"study_id": r.study, "iterations": 1}),
        ("POST", "/model-builds", {"study_id": r.study}),
        ("DELETE", f"/slots/{r.slot}", None),
    ]


@pytest.mark.parametrize("role", ["other", "participant", "member"])
def test_changing_a_studys_rows(world: OwnedWorld, role: str) -> None:
    for method, path, body in _changes(world.rows["mine"], role):
        response = world.api.client.request(method, world.api.url(path), json=body,
                                            headers={"Authorization": f"Bearer {world.tokens[role]}"})
        if role == "member":
            # Past the access check: done, or refused for a reason of its own (no worker, slot booked...).
            assert response.status_code not in (403, 404) and response.status_code < 500, (method, path, response.text)
        else:
            # another researcher: as if it did not exist; a participant: refused for the role, or not theirs
            assert response.status_code in ((404,) if role == "other" else (403, 404)), (method, path, role, response.text)


def test_work_over_every_study_is_admin_only(world: OwnedWorld) -> None:
    for path, body in (("/model-builds", {}), ("/merge-classifiers", {})):
        refused = world.api.post(path, world.tokens["owner"], json=body)
        assert refused.status_code == 403 and "admin-only" in refused.json()["detail"], refused.text
        assert world.api.post(path, world.tokens["admin"], json=body).status_code != 403


def test_watching_and_ending_another_researchers_session_is_refused(world: OwnedWorld) -> None:
    session = world.rows["theirs"].session
    assert world.api.post(f"/sessions/{session}/watch", world.tokens["owner"]).status_code == 404
    assert world.api.post(f"/sessions/{session}/end", world.tokens["owner"], json={"reason": "x"}).status_code == 404
    assert world.api.get(f"/sessions/{session}", world.tokens["other"]).json()["status"] == "live"


def test_recognising_against_another_researchers_models_is_refused(world: OwnedWorld) -> None:
    """A study's models are its researchers' data: recognising with its study_id is refused before any work."""
    theirs = world.rows["theirs"].study
    upload = {"cloud": ("tin.pcd", CLOUD.read_bytes(), "application/octet-stream")}
    for role in ("owner", "participant"):
        refused = world.api.post("/recognitions", world.tokens[role], files=upload, data={"study_id": str(theirs)})
        assert refused.status_code == (404 if role == "owner" else 403), (role, refused.text)
        assert f"study {theirs}" in refused.json()["detail"] or role == "participant", refused.text
    unknown = world.api.post("/recognitions", world.tokens["owner"], files=upload, data={"study_id": "999999"})
    assert unknown.status_code == 404, unknown.text


# --- members --------------------------------------------------------------------------------------

def test_members_are_managed_by_the_owner_or_an_admin(world: OwnedWorld) -> None:
    api, t = world.api, world.tokens
    study = make_study(api, t["owner"], name=f"Members {uuid.uuid4().hex[:4]}")
    path = f"/studies/{study['id']}/members"
    assert api.get(f"/studies/{study['id']}", t["other"]).status_code == 404
    unknown = api.post(path, t["owner"], json={"email": "nobody@example.org"})
    assert unknown.status_code == 404 and unknown.json()["detail"].startswith("email:")
    participant = api.post(path, t["owner"], json={"email": world.emails["participant"]})
    assert participant.status_code == 422 and "participant" in participant.json()["detail"]
    assert api.post(path, t["owner"], json={"email": world.emails["owner"]}).status_code == 409
    added = api.post(path, t["owner"], json={"email": world.emails["other"].upper()})
    assert added.status_code == 201, added.text
    assert [m["owner"] for m in added.json()] == [True, False]
    assert api.post(path, t["owner"], json={"email": world.emails["other"]}).status_code == 409
    # The new member now sees the study and its listing, but may not manage members.
    assert api.get(f"/studies/{study['id']}", t["other"]).status_code == 200
    assert study["id"] in _ids(api.get("/studies", t["other"]).json())
    assert api.post(path, t["other"], json={"email": world.emails["member"]}).status_code == 403
    owner_id = added.json()[0]["user_id"]
    other_id = added.json()[1]["user_id"]
    assert api.delete(f"{path}/{owner_id}", t["admin"]).status_code == 409
    assert api.delete(f"{path}/{other_id}", t["other"]).status_code == 403
    removed = api.delete(f"{path}/{other_id}", t["admin"])
    assert removed.status_code == 200 and len(removed.json()) == 1
    assert api.get(f"/studies/{study['id']}", t["other"]).status_code == 404
    assert api.delete(f"{path}/{other_id}", t["owner"]).status_code == 404
    assert api.get(path, t["participant"]).status_code == 403


def test_no_token_is_401_on_staff_listings(world: OwnedWorld) -> None:
    for path, _, _ in LISTINGS:
        assert world.api.get(path).status_code == 401, path
    assert Path(CLOUD).is_file()


def test_the_seeded_demo_study_is_the_seeded_researchers(api: Api) -> None:
    from backend.cli import SEED_EMAIL, seed
    from backend.models import Study, User

    seed(api.settings, "ws://127.0.0.1:9090")
    with api.session() as db:
        researcher = db.query(User).filter(User.email == SEED_EMAIL).one()
        assert [s.owner_id for s in db.query(Study).all()] == [researcher.id]
