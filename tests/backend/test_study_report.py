"""The study report (`GET /studies/{id}/report`): its figures against the rows a test made, label agreement
before and after a curation, the latest evaluation, who may read it, an empty study, and a query count
that does not grow with the rows."""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta

import pytest
from sqlalchemy import event

from backend.models import (
    Appointment,
    AppointmentStatus,
    Grasp,
    Job,
    JobKind,
    JobStatus,
    ObjectModelRow,
    RobotSession,
    SessionStatus,
    Slot,
    Study,
)
from backend.services.study_report import session_outcome, session_seconds, study_report
from tests.backend.conftest import Api, World, make_study, now
from tests.backend.test_dashboard_api import account, fast_world


@dataclass
class SessionSpec:
    user: str
    started_h_ago: float
    length_h: float | None  # None: no time limit
    ended_h_ago: float | None  # None: still live
    reason: str | None
    records: list[tuple[str | None, bool, bool | None]]  # (label, pickup succeeded, placement hit)


def _user_id(api: Api, token: str) -> int:
    return int(api.get("/users/me", token).json()["id"])


def add_sessions(api: Api, world: World, specs: list[SessionSpec]) -> list[int]:
    """Write each session (with its slot and appointment) and its grasp records as they would stand."""
    t = now()
    ids = []
    with api.session() as db:
        for spec in specs:
            start = t - timedelta(hours=spec.started_h_ago)
            end = start + timedelta(hours=spec.length_h) if spec.length_h is not None else None
            slot = Slot(condition_id=world.condition["id"], study_id=world.study["id"], robot_id=world.robot["id"],
                        start=start, end=end, on_the_fly=spec.length_h is None)
            db.add(slot)
            db.flush()
            live = spec.ended_h_ago is None
            appointment = Appointment(slot_id=slot.id, study_id=world.study["id"], user_id=_user_id(api, spec.user),
                                      status=AppointmentStatus.active if live else AppointmentStatus.completed,
                                      slot_claim=slot.id)
            db.add(appointment)
            db.flush()
            session = RobotSession(
                appointment_id=appointment.id, study_id=world.study["id"], condition_id=world.condition["id"],
                robot_id=world.robot["id"], user_id=appointment.user_id,
                status=SessionStatus.live if live else SessionStatus.ended, started_at=start, ends_at=end,
                ended_at=None if live else t - timedelta(hours=spec.ended_h_ago or 0), end_reason=spec.reason)
            db.add(session)
            db.flush()
            ids.append(session.id)
            for label, success, hit in spec.records:
                db.add(record(world, session.id, label, success, hit, start))
        db.commit()
    return ids


def record(world: World, session_id: int | None, label: str | None, success: bool = True, hit: bool | None = None,
           at: datetime | None = None) -> Grasp:
    return Grasp(session_id=session_id, study_id=world.study["id"], robot_id=world.robot["id"],
                 source="robot" if session_id else "import", captured_at=at or now(), raw_label=label,
                 cloud_sha256="0" * 64, cloud_format="pcd", cloud_points=10, cloud_has_color=False, success=success,
                 placement_section=None if hit is None else 2, placement_hit=hit, extra={})


def test_session_outcomes_and_their_hours() -> None:
    t = now()
    hour = timedelta(hours=1)
    assert session_outcome(SessionStatus.live, t + hour, None, None, t) == "running"
    assert session_outcome(SessionStatus.live, None, None, None, t) == "running"
    assert session_outcome(SessionStatus.live, t - hour, None, None, t) == "completed"  # past its time, not reaped yet
    assert session_outcome(SessionStatus.ended, t - hour, t - hour, "time_up", t) == "completed"
    assert session_outcome(SessionStatus.ended, t - hour, t - 2 * hour, "ended_by_participant", t) == "ended_early"
    assert session_outcome(SessionStatus.ended, t - hour, t - 2 * hour, "ended_by_researcher: left", t) == "ended_early"
    assert session_outcome(SessionStatus.ended, None, t, "ended_by_participant", t) == "completed"
    assert session_outcome(SessionStatus.ended, None, t, "ended_by_researcher", t) == "ended_early"
    assert session_seconds(SessionStatus.live, t - 2 * hour, t - hour, None, t) == 3600  # stops at its end time
    assert session_seconds(SessionStatus.live, t - hour, None, None, t) == 3600
    assert session_seconds(SessionStatus.ended, t - 3 * hour, t, t - 2.5 * hour, t) == 1800


def test_the_report_counts_the_rows_and_agreement_rises_with_curation(api: Api) -> None:
    w = fast_world(api)
    p1, p2 = account(api), account(api)
    account(api)  # a participant without a session: not counted
    specs = [
        SessionSpec(p1, 2, 1, 1, "time_up", [("Mug", True, True), ("mug", True, True), ("mugs", False, None),
                                              ("cup", True, False)]),
        SessionSpec(p2, 3, 1, 2.5, "ended_by_participant", [("bowl", True, True), (" Bowl ", True, None)]),
        SessionSpec(p1, 0.25, 1, None, None, [("", True, None)]),
    ]
    add_sessions(api, w, specs)
    with api.session() as db:
        db.add(record(w, None, "bowl"))  # an imported record: in the study, in no session
        db.commit()

    report = api.get(f"/studies/{w.study['id']}/report", w.researcher)
    assert report.status_code == 200, report.text
    r = report.json()
    assert r["study_id"] == w.study["id"] and r["study_name"] == w.study["name"]
    assert r["participants"] == 2
    hours = 1 + 0.5 + 0.25  # the running one so far
    assert r["sessions"] == {"total": 3, "completed": 1, "ended_early": 1, "running": 1,
                             "hours": pytest.approx(hours, abs=0.01)}
    records = [rec for s in specs for rec in s.records]
    g = r["grasps"]
    assert g["total"] == len(records) + 1 and g["in_sessions"] == len(records)
    assert g["per_hour"] == pytest.approx(len(records) / hours, rel=0.01)
    assert g["success_rate"] == pytest.approx((sum(ok for _, ok, _ in records) + 1) / (len(records) + 1))
    placed = [hit for _, _, hit in records if hit is not None]
    assert (g["placement_attempts"], g["placement_hits"]) == (len(placed), sum(placed))
    assert g["placement_hit_rate"] == pytest.approx(sum(placed) / len(placed))
    labels = r["labels"]
    assert (labels["labelled_records"], labels["unlabelled_records"]) == (7, 1)
    assert labels["distinct_raw_labels"] == 6  # Mug, mug, mugs, cup, bowl, Bowl
    # nothing curated yet: no object, so no agreement to measure
    assert labels["objects"] == 0 and labels["agreement_before"] is None and labels["agreement_after"] is None
    assert r["objects"] == [] and r["models"] == 0 and r["models_per_object"] is None and r["evaluation"] is None

    for raw, name in ((["Mug", "mug", "mugs", "cup"], "mug"), (["bowl", "Bowl"], "bowl")):
        assigned = api.post(f"/studies/{w.study['id']}/labels/assign", w.researcher,
                            json={"raw_labels": raw, "new_object_name": name})
        assert assigned.status_code == 200, assigned.text
    objects = {o["name"]: o for o in api.get(f"/studies/{w.study['id']}/report", w.researcher).json()["objects"]}
    mug, bowl = objects["mug"], objects["bowl"]
    with api.session() as db:
        for label, object_id, active in (("mug", mug["object_id"], True), ("mug", mug["object_id"], True),
                                         ("bowl", bowl["object_id"], True), ("bowl", bowl["object_id"], False)):
            db.add(ObjectModelRow(study_id=w.study["id"], label=label, object_id=object_id, blob_sha256="0" * 64,
                                  points=100, views=[], grasps=[], active=active))
        db.commit()

    after = api.get(f"/studies/{w.study['id']}/report", w.researcher).json()
    labels = after["labels"]
    assert labels["objects"] == 2 and labels["labelled_records_on_objects"] == 7
    # mug: four texts once each (raw 1 of 4), read as mug three times and cup once (3 of 4);
    # bowl: "bowl" twice and "Bowl" once (raw 2 of 3), all one word read as curation reads it (3 of 3)
    assert labels["agreement_before"] == pytest.approx((1 + 2) / 7)
    assert labels["agreement_after"] == pytest.approx((3 + 3) / 7)
    rows = {o["name"]: o for o in after["objects"]}
    assert {k: v for k, v in rows["mug"].items() if k not in ("object_id", "top_label")} == {
        "name": "mug", "records": 4, "labelled_records": 4, "distinct_labels": 4, "models": 2,
        "agreement_before": 0.25, "agreement": 0.75}
    assert (rows["bowl"]["records"], rows["bowl"]["models"], rows["bowl"]["top_label"]) == (3, 1, "bowl")
    assert rows["bowl"]["agreement_before"] == pytest.approx(2 / 3) and rows["bowl"]["agreement"] == 1.0
    assert after["models"] == 3 and after["models_per_object"] == 1.5  # 3 active models of 2 objects


def test_the_latest_succeeded_evaluation_of_the_study_is_reported(api: Api) -> None:
    w = fast_world(api)
    other_researcher = account(api, "researcher")
    other = make_study(api, other_researcher, name="Another study")
    t = now()

    def evaluation(study_id: int, status: JobStatus, finished_h_ago: float, accuracy: float) -> Job:
        return Job(kind=JobKind.evaluation, status=status, params={"study_id": study_id, "iterations": 2},
                   finished_at=t - timedelta(hours=finished_h_ago), result={
                       "accuracy_mean": accuracy, "accuracy_std": 0.05,
                       "iterations": [{"accuracy": accuracy - 0.05}, {"accuracy": accuracy + 0.05}],
                       "confusion": {"labels": ["mug", "bowl"], "predicted": ["mug", "bowl", "unknown"],
                                     "matrix": [[3, 1, 0], [0, 2, 1]]}, "models_per_object": 1.25})

    with api.session() as db:
        jobs = [evaluation(w.study["id"], JobStatus.succeeded, 3, 0.6),
                evaluation(w.study["id"], JobStatus.succeeded, 2, 0.8),  # the one to report
                evaluation(w.study["id"], JobStatus.failed, 1, 0.0),
                evaluation(other["id"], JobStatus.succeeded, 0.5, 0.9),
                Job(kind=JobKind.model_build, status=JobStatus.succeeded, params={"study_id": w.study["id"]},
                    finished_at=t, result={"models": 3})]
        db.add_all(jobs)
        db.commit()
        expected = jobs[1].id
    e = api.get(f"/studies/{w.study['id']}/report", w.researcher).json()["evaluation"]
    assert e["job_id"] == expected and e["accuracy_mean"] == 0.8 and e["accuracy_std"] == 0.05
    assert e["iterations"] == 2 and e["models_per_object"] == 1.25
    assert e["confusion"] == {"labels": ["mug", "bowl"], "predicted": ["mug", "bowl", "unknown"],
                              "matrix": [[3, 1, 0], [0, 2, 1]]}
    assert api.get(f"/studies/{other['id']}/report", other_researcher).json()["evaluation"]["accuracy_mean"] == 0.9


def test_owner_members_and_admins_read_the_report_no_one_else(api: Api) -> None:
    w = fast_world(api)
    member_email = f"member-{uuid.uuid4().hex[:6]}@example.org"
    member, stranger, participant = account(api, "researcher", member_email), account(api, "researcher"), account(api)
    added = api.post(f"/studies/{w.study['id']}/members", w.researcher, json={"email": member_email})
    assert added.status_code == 201, added.text
    path = f"/studies/{w.study['id']}/report"
    for token in (w.researcher, member, w.admin):
        assert api.get(path, token).status_code == 200
    refused = api.get(path, stranger)
    assert refused.status_code == 404 and refused.json()["detail"] == f"study {w.study['id']} not found"
    assert api.get(path, participant).status_code == 403
    assert api.get(path).status_code == 401
    missing = api.get("/studies/999999/report", w.researcher)
    assert missing.status_code == 404 and "study 999999" in missing.json()["detail"]


def test_an_empty_study_reports_zeros_and_nulls_and_rows_add_no_queries(api: Api) -> None:
    w = fast_world(api)
    r = api.get(f"/studies/{w.study['id']}/report", w.researcher).json()
    assert r["participants"] == 0
    assert r["sessions"] == {"total": 0, "completed": 0, "ended_early": 0, "running": 0, "hours": 0.0}
    assert r["grasps"] == {"total": 0, "in_sessions": 0, "successes": 0, "per_hour": None, "success_rate": None,
                           "placement_attempts": 0, "placement_hits": 0, "placement_hit_rate": None}
    assert r["labels"]["labelled_records"] == 0 and r["labels"]["agreement_before"] is None
    assert r["objects"] == [] and r["models_per_object"] is None and r["evaluation"] is None

    def queries_for_report() -> int:
        with api.session() as db:
            study = db.get(Study, w.study["id"])
            statements: list[str] = []
            listener = lambda *args: statements.append(args[2])  # noqa: E731 - (conn, cursor, statement, ...)
            event.listen(db.get_bind(), "before_cursor_execute", listener)
            try:
                study_report(db, study)
            finally:
                event.remove(db.get_bind(), "before_cursor_execute", listener)
            return len(statements)

    p = account(api)
    add_sessions(api, w, [SessionSpec(p, 3, 1, 2, "time_up", [("mug", True, None)])])
    assert api.post(f"/studies/{w.study['id']}/labels/assign", w.researcher,
                    json={"raw_labels": ["mug"], "new_object_name": "mug"}).status_code == 200
    small = queries_for_report()
    add_sessions(api, w, [SessionSpec(p, 1, 1, 0, "time_up", [(f"label {i}", True, True) for i in range(12)]),
                          SessionSpec(p, 5, 1, 4, "time_up", [("mug", i % 2 == 0, None) for i in range(5)])])
    assigned = api.post(f"/studies/{w.study['id']}/labels/assign", w.researcher,
                        json={"raw_labels": ["label 1", "label 2"], "new_object_name": "label"})
    assert assigned.status_code == 200, assigned.text
    assert queries_for_report() == small  # more sessions, records and objects: the same queries
