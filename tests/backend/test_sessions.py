"""Beginning sessions (MAC fields), ending them, the server-side timer, logs and the CSV export."""

from __future__ import annotations

import csv
import io
import time
from datetime import datetime, timedelta

from backend.core.security import MacFields, mac_matches
from backend.services.sessions import reap_once
from tests.backend.conftest import Api, iso, live_slot, make_world, now, register, table_counts


def test_begin_returns_robot_url_and_a_verifiable_mac(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    appointment_id = live_slot(api, w, p, seconds_left=300)
    response = api.post(f"/appointments/{appointment_id}/begin", p)
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["robot_url"] == "ws://127.0.0.1:9090" and body["robot_id"] == w.robot["id"]
    auth = body["auth"]
    assert set(auth) == {"mac", "client", "dest", "rand", "t", "level", "end"}
    assert auth["dest"] == f"robot:{w.robot['id']}" and auth["level"] == "control" and len(auth["mac"]) == 128
    assert auth["end"] == int(datetime.fromisoformat(body["ends_at"]).timestamp())
    assert abs(auth["t"] - time.time()) < 5
    assert mac_matches(w.robot["secret"], MacFields(**auth))
    assert not mac_matches("some-other-secret-xx", MacFields(**auth))
    # beginning again during the session hands out fresh fields for the same session
    again = api.post(f"/appointments/{appointment_id}/begin", p).json()
    assert again["session_id"] == body["session_id"] and again["auth"]["rand"] != auth["rand"]


def test_rosauth_worked_example() -> None:
    from backend.core.security import rosauth_mac

    # The example of rosauth's documentation (see shared/reference/rosbridge.md).
    assert rosauth_mac("abcdefghijklmnop", "192.168.1.101", "192.168.1.111", "xyzabc", 1700000000, "admin",
                       1700000120) == ("982c7fa52085714b781f045ab6e94c99190d6caa801a9f2c7c49a7aa84cf1ee7"
                                       "9aab77f904ffd8c1b2158903f0699426a73c3c70341bf3a22709844d757ff9cc")


def test_only_the_owner_may_begin(api: Api) -> None:
    w = make_world(api)
    owner, intruder = register(api, "owner@example.org"), register(api, "intruder@example.org")
    appointment_id = live_slot(api, w, owner)
    before = table_counts(api)
    refused = api.post(f"/appointments/{appointment_id}/begin", intruder)
    assert refused.status_code == 404 and refused.json()["detail"] == f"appointment {appointment_id} not found"
    assert api.post(f"/appointments/{appointment_id}/begin", w.researcher).status_code == 404
    assert api.post("/appointments/31337/begin", owner).status_code == 404
    assert table_counts(api) == before


def test_begin_outside_the_window_is_refused(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    slot = api.post(f"/studies/{w.study['id']}/slots", w.researcher,
                    json={"condition_id": w.condition["id"], "starts": [iso(now() + timedelta(hours=1))]}).json()[0]
    appointment = api.post(f"/slots/{slot['id']}/book", p).json()
    early = api.post(f"/appointments/{appointment['id']}/begin", p)
    assert early.status_code == 409 and "too early" in early.json()["detail"]
    api.delete(f"/appointments/{appointment['id']}", p)
    past = live_slot(api, w, p, seconds_left=-5, started_ago=600)
    late = api.post(f"/appointments/{past}/begin", p)
    assert late.status_code == 409 and "window has passed" in late.json()["detail"]


def test_robot_busy_with_another_session(api: Api) -> None:
    w = make_world(api, parallel_allowed=True)
    p1, p2 = register(api, "one@example.org"), register(api, "two@example.org")
    a1 = live_slot(api, w, p1)
    a2 = live_slot(api, w, p2)  # written directly, so it overlaps; begin still guards the robot
    assert api.post(f"/appointments/{a1}/begin", p1).status_code == 200
    busy = api.post(f"/appointments/{a2}/begin", p2)
    assert busy.status_code == 409 and "busy" in busy.json()["detail"]


def test_end_session_and_view_it(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    session_id = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()["session_id"]
    live = api.get(f"/sessions/{session_id}", p).json()
    assert live["status"] == "live" and live["score"] == 0 and live["grasps"] == []
    ended = api.post(f"/sessions/{session_id}/end", p).json()
    assert ended["status"] == "ended" and ended["end_reason"] == "ended_by_participant"
    assert api.post(f"/sessions/{session_id}/end", p).json()["ended_at"] == ended["ended_at"]
    other = register(api, "nosy@example.org")
    assert api.get(f"/sessions/{session_id}", other).status_code == 404
    assert api.get(f"/sessions/{session_id}", w.researcher).status_code == 200
    assert [s["id"] for s in api.get("/sessions", p).json()] == [session_id]


def test_session_timer_ends_the_session_on_the_server(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    session_id = api.post(f"/appointments/{live_slot(api, w, p, seconds_left=1.5)}/begin", p).json()["session_id"]
    time.sleep(2)
    # nothing from the browser: the reaper alone ends it
    with api.session() as db:
        assert reap_once(db, api.settings) == 1
    body = api.get(f"/sessions/{session_id}", w.researcher).json()
    assert body["status"] == "ended" and body["end_reason"] == "time_up"
    assert datetime.fromisoformat(body["ended_at"]) == datetime.fromisoformat(body["ends_at"])
    refused = api.post(f"/sessions/{session_id}/logs", p, json={"type": "string", "label": "x", "entry": "late"})
    assert refused.status_code == 409


def test_reaper_thread_runs_inside_the_server(database_url: str, tmp_path) -> None:  # noqa: ANN001
    from fastapi.testclient import TestClient

    from backend.main import create_app
    from tests.backend.conftest import Api as ApiT
    from tests.backend.conftest import _truncate, make_settings

    _truncate(database_url)
    settings = make_settings(database_url, tmp_path, session_reaper_interval_seconds=0.2)
    app = create_app(settings, run_reaper=True)
    with TestClient(app) as client:
        client.cookies.clear()
        api = ApiT(client, settings, app)
        w = make_world(api)
        p = register(api)
        session_id = api.post(f"/appointments/{live_slot(api, w, p, seconds_left=1)}/begin", p).json()["session_id"]
        deadline = time.time() + 10
        from backend.models import RobotSession

        while time.time() < deadline:
            with api.session() as db:
                if db.get(RobotSession, session_id).status.value == "ended":
                    break
            time.sleep(0.2)
        with api.session() as db:
            assert db.get(RobotSession, session_id).end_reason == "time_up"


def test_logs_during_session_and_csv_export(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    session_id = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()["session_id"]
    for body in ({"type": "string", "label": "note", "entry": "picked the cup"},
                 {"type": "numeric", "label": "latency_ms", "entry": 42.5},
                 {"type": "json", "label": "goal", "entry": {"x": 0.5, "y": [1, 2]}},
                 {"type": "score", "label": "bonus", "entry": 7}):
        response = api.post(f"/sessions/{session_id}/logs", p, json=body)
        assert response.status_code == 201, response.text
    bad = api.post(f"/sessions/{session_id}/logs", p, json={"type": "numeric", "label": "x", "entry": "fast"})
    assert bad.status_code == 422 and "number" in bad.json()["detail"]
    stranger = register(api, "stranger@example.org")
    assert api.post(f"/sessions/{session_id}/logs", stranger,
                    json={"type": "string", "label": "x", "entry": "y"}).status_code == 404
    # the page's own `score` entry is kept as a log entry but scores nothing: points come from the robot
    assert api.get(f"/sessions/{session_id}", p).json()["score"] == 0
    logs = api.get(f"/sessions/{session_id}/logs", p).json()
    assert [entry["type"] for entry in logs] == ["string", "numeric", "json", "score"]

    export = api.get(f"/studies/{w.study['id']}/export.csv", w.researcher)
    assert export.status_code == 200 and export.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(export.text)))
    assert len(rows) == 4 and {r["session_id"] for r in rows} == {str(session_id)}
    assert rows[2]["log_type"] == "json" and rows[2]["log_entry"] == '{"x": 0.5, "y": [1, 2]}'
    assert api.get(f"/studies/{w.study['id']}/export.csv", p).status_code == 403


def test_study_with_sessions_cannot_be_deleted(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    api.post(f"/appointments/{live_slot(api, w, p)}/begin", p)
    before = table_counts(api)
    refused = api.delete(f"/studies/{w.study['id']}", w.researcher)
    assert refused.status_code == 409 and table_counts(api) == before
    empty = api.post("/studies", w.researcher, json={"name": "Empty", "start_date": iso(now()),
                                                     "end_date": iso(now() + timedelta(days=1))}).json()
    assert api.delete(f"/studies/{empty['id']}", w.researcher).status_code == 200


def test_study_dates_and_length_validation(api: Api) -> None:
    w = make_world(api)
    backwards = api.post("/studies", w.researcher, json={"name": "B", "start_date": iso(now()),
                                                         "end_date": iso(now() - timedelta(days=1))})
    assert backwards.status_code == 422 and "end_date" in backwards.json()["detail"]
    api.post(f"/studies/{w.study['id']}/slots", w.researcher,
             json={"condition_id": w.condition["id"], "starts": [iso(now() + timedelta(hours=1))]})
    locked = api.patch(f"/studies/{w.study['id']}", w.researcher, json={"session_minutes": 30})
    assert locked.status_code == 409
    assert api.get(f"/studies/{w.study['id']}", w.researcher).json()["session_minutes"] == 10


def test_studies_say_what_each_achievement_scores(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    points = api.get(f"/studies/{w.study['id']}", p).json()["points"]
    assert points == {"grasp": api.settings.points_per_grasp, "placement_hit": api.settings.points_per_placement_hit,
                      "wanted_bonus": api.settings.points_wanted_bonus}
    assert api.get("/studies", p).json()[0]["points"] == points


def test_bridges_can_ask_about_the_session_behind_a_mac(api: Api) -> None:
    from tests.backend.conftest import make_robot

    w = make_world(api)
    p = register(api)
    started = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()
    rand = started["auth"]["rand"]
    robot = w.robot["token"]
    live = api.get(f"/robot/grants/{rand}", robot).json()
    assert live["id"] == started["session_id"] and live["status"] == "live"
    api.post(f"/sessions/{started['session_id']}/end", p)
    assert api.get(f"/robot/grants/{rand}", robot).json()["status"] == "ended"
    assert api.get("/robot/grants/not-issued-here", robot).status_code == 404
    other = make_robot(api, w.admin, "pr2-other")
    assert api.get(f"/robot/grants/{rand}", other["token"]).status_code == 404  # another robot's MAC
    assert api.get(f"/robot/grants/{rand}", p).status_code == 401  # a user token is not a robot token
