"""RMS scheduling rules, each on SQLite and PostgreSQL."""

from __future__ import annotations

import random
import time
from datetime import timedelta

from backend.core.db import utcnow
from backend.models import Study
from backend.services import scheduling
from tests.backend.conftest import (
    Api,
    iso,
    live_slot,
    make_condition,
    make_robot,
    make_study,
    make_world,
    now,
    register,
    table_counts,
)


def _slots(api: Api, token: str, study_id: int, condition_id: int, *starts):  # noqa: ANN202
    return api.post(f"/studies/{study_id}/slots", token,
                    json={"condition_id": condition_id, "starts": [iso(s) for s in starts]})


def test_slot_end_is_start_plus_session_length(api: Api) -> None:
    w = make_world(api, session_minutes=15)
    start = now() + timedelta(hours=1)
    response = _slots(api, w.researcher, w.study["id"], w.condition["id"], start)
    assert response.status_code == 201
    slot = response.json()[0]
    assert slot["end"] is not None
    from datetime import datetime
    assert datetime.fromisoformat(slot["end"]) - datetime.fromisoformat(slot["start"]) == timedelta(minutes=15)


def test_series_of_slots(api: Api) -> None:
    w = make_world(api, session_minutes=10)
    first = now() + timedelta(hours=1)
    response = api.post(f"/studies/{w.study['id']}/slots", w.researcher, json={
        "condition_id": w.condition["id"], "series": {"first_start": iso(first), "count": 4, "gap_minutes": 5}})
    assert response.status_code == 201
    starts = [s["start"] for s in response.json()]
    assert len(starts) == 4
    listed = api.get(f"/studies/{w.study['id']}/slots", w.researcher).json()
    assert [s["start"] for s in listed] == starts and not any(s["booked"] for s in listed)


def test_overlap_refused_in_non_parallel_study_across_robots(api: Api) -> None:
    w = make_world(api, parallel_allowed=False)
    other_robot = make_robot(api, w.admin, "pr2-b")
    second = make_condition(api, w.researcher, w.study["id"], other_robot["id"], "assist")
    start = now() + timedelta(hours=2)
    assert _slots(api, w.researcher, w.study["id"], w.condition["id"], start).status_code == 201
    clash = _slots(api, w.researcher, w.study["id"], second["id"], start + timedelta(minutes=5))
    assert clash.status_code == 409 and "not parallel" in clash.json()["detail"]
    # back to back is not an overlap
    assert _slots(api, w.researcher, w.study["id"], second["id"], start + timedelta(minutes=10)).status_code == 201


def test_parallel_study_allows_overlap_on_different_robots_never_on_one_robot(api: Api) -> None:
    w = make_world(api, parallel_allowed=True)
    other_robot = make_robot(api, w.admin, "pr2-b")
    second = make_condition(api, w.researcher, w.study["id"], other_robot["id"], "assist")
    start = now() + timedelta(hours=2)
    assert _slots(api, w.researcher, w.study["id"], w.condition["id"], start).status_code == 201
    assert _slots(api, w.researcher, w.study["id"], second["id"], start).status_code == 201
    same_robot = _slots(api, w.researcher, w.study["id"], w.condition["id"], start + timedelta(minutes=3))
    assert same_robot.status_code == 409 and "robot" in same_robot.json()["detail"]


def test_overlap_on_a_robot_is_refused_across_studies(api: Api) -> None:
    w = make_world(api, parallel_allowed=True)
    other = make_study(api, w.researcher, name="Other", parallel_allowed=True)
    other_condition = make_condition(api, w.researcher, other["id"], w.robot["id"])
    start = now() + timedelta(hours=3)
    assert _slots(api, w.researcher, w.study["id"], w.condition["id"], start).status_code == 201
    assert _slots(api, w.researcher, other["id"], other_condition["id"], start).status_code == 409


def test_bad_slot_requests_create_nothing(api: Api) -> None:
    w = make_world(api)
    before = table_counts(api)
    ok_start = now() + timedelta(hours=1)
    past = _slots(api, w.researcher, w.study["id"], w.condition["id"], ok_start, now() - timedelta(hours=1))
    assert past.status_code == 422 and "in the past" in past.json()["detail"]
    outside = _slots(api, w.researcher, w.study["id"], w.condition["id"], ok_start, now() + timedelta(days=60))
    assert outside.status_code == 422 and "outside the study's dates" in outside.json()["detail"]
    self_overlap = _slots(api, w.researcher, w.study["id"], w.condition["id"], ok_start, ok_start + timedelta(minutes=1))
    assert self_overlap.status_code == 409
    neither = api.post(f"/studies/{w.study['id']}/slots", w.researcher, json={"condition_id": w.condition["id"]})
    assert neither.status_code == 422
    naive = api.post(f"/studies/{w.study['id']}/slots", w.researcher,
                     json={"condition_id": w.condition["id"], "starts": ["2031-01-01T10:00:00"]})
    assert naive.status_code == 422 and "timezone" in str(naive.json()["detail"])
    assert table_counts(api) == before


def test_unlimited_study_takes_no_slots(api: Api) -> None:
    w = make_world(api, session_minutes=0, on_the_fly_allowed=True)
    response = _slots(api, w.researcher, w.study["id"], w.condition["id"], now() + timedelta(hours=1))
    assert response.status_code == 422 and "unlimited" in response.json()["detail"]


def _future_slots(api: Api, w, count: int = 3) -> list[dict]:  # noqa: ANN001
    first = now() + timedelta(hours=1)
    response = api.post(f"/studies/{w.study['id']}/slots", w.researcher, json={
        "condition_id": w.condition["id"], "series": {"first_start": iso(first), "count": count, "gap_minutes": 0}})
    assert response.status_code == 201
    return response.json()


def test_booking_one_open_booking_per_participant(api: Api) -> None:
    w = make_world(api)
    a, b, _ = _future_slots(api, w)
    p = register(api)
    assert api.post(f"/slots/{a['id']}/book", p).status_code == 201
    second = api.post(f"/slots/{b['id']}/book", p)
    assert second.status_code == 409 and "already have an open appointment" in second.json()["detail"]


def test_double_booking_a_slot_is_refused_and_changes_nothing(api: Api) -> None:
    w = make_world(api)
    a, *_ = _future_slots(api, w)
    p1, p2 = register(api, "one@example.org"), register(api, "two@example.org")
    assert api.post(f"/slots/{a['id']}/book", p1).status_code == 201
    before = table_counts(api)
    taken = api.post(f"/slots/{a['id']}/book", p2)
    assert taken.status_code == 409 and "already booked" in taken.json()["detail"]
    assert table_counts(api) == before
    assert api.post("/slots/987654/book", p2).status_code == 404


def test_booking_a_started_or_past_slot_is_refused(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    other = register(api, "x@example.org")
    appointment_id = live_slot(api, w, other)  # a slot running now
    slot_id = api.get(f"/appointments/{appointment_id}", other).json()["slot_id"]
    api.delete(f"/appointments/{appointment_id}", other)
    refused = api.post(f"/slots/{slot_id}/book", p)
    assert refused.status_code == 409 and "already started or is past" in refused.json()["detail"]


def test_cancel_frees_the_slot_and_only_owner_or_researcher_may_cancel(api: Api) -> None:
    w = make_world(api)
    a, *_ = _future_slots(api, w)
    p1, p2 = register(api, "one@example.org"), register(api, "two@example.org")
    appointment = api.post(f"/slots/{a['id']}/book", p1).json()
    assert api.delete(f"/appointments/{appointment['id']}", p2).status_code == 404  # not theirs: as if it did not exist
    assert api.delete(f"/appointments/{appointment['id']}", p1).status_code == 200
    assert api.delete(f"/appointments/{appointment['id']}", p1).status_code == 409
    assert api.post(f"/slots/{a['id']}/book", p2).status_code == 201


def _complete_session(api: Api, w, token: str) -> None:  # noqa: ANN001
    appointment_id = live_slot(api, w, token)
    started = api.post(f"/appointments/{appointment_id}/begin", token)
    assert started.status_code == 200, started.text
    assert api.post(f"/sessions/{started.json()['session_id']}/end", token).status_code == 200


def test_non_repeatable_study_refuses_a_second_participation(api: Api) -> None:
    w = make_world(api, repeatable=False)
    p = register(api)
    _complete_session(api, w, p)
    a, *_ = _future_slots(api, w)
    again = api.post(f"/slots/{a['id']}/book", p)
    assert again.status_code == 409 and "not repeatable" in again.json()["detail"]


def test_repeatable_study_allows_another_participation(api: Api) -> None:
    w = make_world(api, repeatable=True)
    p = register(api)
    _complete_session(api, w, p)
    a, *_ = _future_slots(api, w)
    assert api.post(f"/slots/{a['id']}/book", p).status_code == 201


def test_anonymous_participants_only_where_allowed(api: Api) -> None:
    w = make_world(api, anonymous_allowed=False, on_the_fly_allowed=True)
    guest = api.post("/auth/guest").json()["access_token"]
    api.client.cookies.clear()
    refused = api.post(f"/studies/{w.study['id']}/join", guest)
    assert refused.status_code == 403 and "anonymous" in refused.json()["detail"]
    assert api.get("/studies", guest).json() == []


# --- on-the-fly -----------------------------------------------------------------------------------

def test_on_the_fly_needs_the_study_to_allow_it(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=False)
    p = register(api)
    response = api.post(f"/studies/{w.study['id']}/join", p)
    assert response.status_code == 409 and "book a slot" in response.json()["detail"]


def test_on_the_fly_join_gets_a_slot_now_when_the_robot_is_free(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True, session_minutes=5)
    p = register(api)
    joined = api.post(f"/studies/{w.study['id']}/join", p)
    assert joined.status_code == 200, joined.text
    body = joined.json()
    assert body["status"] == "ready" and body["position"] is None
    slot = body["appointment"]["slot"]
    assert slot["on_the_fly"] and slot["condition_id"] == w.condition["id"]
    started = api.post(f"/appointments/{body['appointment']['id']}/begin", p)
    assert started.status_code == 200
    assert api.get(f"/studies/{w.study['id']}/queue/me", p).json()["status"] == "started"


def test_on_the_fly_assigns_the_condition_with_fewest_slots_ties_at_random(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True, parallel_allowed=True)
    robot_b = make_robot(api, w.admin, "pr2-b")
    cond_b = make_condition(api, w.researcher, w.study["id"], robot_b["id"], "assist")
    with api.session() as db:
        study = db.get(Study, w.study["id"])
        picks = {scheduling.available_condition(db, study, utcnow(), random.Random(seed)).condition.id
                 for seed in range(20)}
    assert picks == {w.condition["id"], cond_b["id"]}  # a tie: both get chosen
    _slots(api, w.researcher, w.study["id"], w.condition["id"], now() + timedelta(days=2))
    with api.session() as db:
        study = db.get(Study, w.study["id"])
        picks = {scheduling.available_condition(db, study, utcnow(), random.Random(seed)).condition.id
                 for seed in range(20)}
    assert picks == {cond_b["id"]}  # condition A has more slots now


def test_on_the_fly_not_started_while_a_session_runs(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True, parallel_allowed=False)
    robot_b = make_robot(api, w.admin, "pr2-b")
    make_condition(api, w.researcher, w.study["id"], robot_b["id"], "assist")
    first = register(api, "first@example.org")
    appointment_id = live_slot(api, w, first)
    assert api.post(f"/appointments/{appointment_id}/begin", first).status_code == 200
    second = register(api, "second@example.org")
    queued = api.post(f"/studies/{w.study['id']}/join", second).json()
    # the other robot is free, but the study is not parallel
    assert queued["status"] == "waiting" and queued["position"] == 1
    assert "session of this study is running" in queued["note"]


def test_on_the_fly_not_started_when_the_next_booked_slot_starts_too_soon(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True, session_minutes=10)
    booker = register(api, "booker@example.org")
    slot = _slots(api, w.researcher, w.study["id"], w.condition["id"], now() + timedelta(minutes=6)).json()[0]
    assert api.post(f"/slots/{slot['id']}/book", booker).status_code == 201
    walk_in = register(api, "walkin@example.org")
    queued = api.post(f"/studies/{w.study['id']}/join", walk_in).json()
    assert queued["status"] == "waiting"
    assert "booked session on the robot starts before yours would end" in queued["note"]


def test_unbooked_future_slots_do_not_block_on_the_fly(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True, session_minutes=10)
    _slots(api, w.researcher, w.study["id"], w.condition["id"], now() + timedelta(minutes=6))
    walk_in = register(api, "walkin@example.org")
    assert api.post(f"/studies/{w.study['id']}/join", walk_in).json()["status"] == "ready"


def test_queue_positions_wait_estimates_and_hand_over(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True, session_minutes=10)
    tokens = [register(api, f"q{i}@example.org") for i in range(3)]
    first = api.post(f"/studies/{w.study['id']}/join", tokens[0]).json()
    assert first["status"] == "ready"
    session_id = api.post(f"/appointments/{first['appointment']['id']}/begin", tokens[0]).json()["session_id"]
    second = api.post(f"/studies/{w.study['id']}/join", tokens[1]).json()
    third = api.post(f"/studies/{w.study['id']}/join", tokens[2]).json()
    assert (second["position"], third["position"]) == (1, 2)
    assert 9 * 60 < second["estimated_wait_seconds"] <= 10 * 60
    assert abs(third["estimated_wait_seconds"] - second["estimated_wait_seconds"] - 600) < 5
    # joining twice keeps the place
    assert api.post(f"/studies/{w.study['id']}/join", tokens[2]).json()["position"] == 2
    api.post(f"/sessions/{session_id}/end", tokens[0])
    now_second = api.get(f"/studies/{w.study['id']}/queue/me", tokens[1]).json()
    now_third = api.get(f"/studies/{w.study['id']}/queue/me", tokens[2]).json()
    assert now_second["status"] == "ready" and now_second["appointment"] is not None
    assert now_third["status"] == "waiting" and now_third["position"] == 1
    everyone = api.get(f"/studies/{w.study['id']}/queue", w.researcher).json()
    assert [e["status"] for e in everyone] == ["ready", "waiting"]


def test_an_unclaimed_offer_expires_and_passes_on(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True)
    api.settings.queue_offer_seconds = 2
    slow, next_ = register(api, "slow@example.org"), register(api, "next@example.org")
    offered = api.post(f"/studies/{w.study['id']}/join", slow).json()
    assert offered["status"] == "ready"
    time.sleep(2.1)
    api.post(f"/studies/{w.study['id']}/join", next_)
    assert api.get(f"/studies/{w.study['id']}/queue/me", slow).json()["status"] == "expired"
    assert api.get(f"/studies/{w.study['id']}/queue/me", next_).json()["status"] == "ready"
    late = api.post(f"/appointments/{offered['appointment']['id']}/begin", slow)
    assert late.status_code == 409


def test_leaving_the_queue_gives_the_robot_back(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True)
    p1, p2 = register(api, "a@example.org"), register(api, "b@example.org")
    assert api.post(f"/studies/{w.study['id']}/join", p1).json()["status"] == "ready"
    assert api.post(f"/studies/{w.study['id']}/join", p2).json()["status"] == "waiting"
    assert api.delete(f"/studies/{w.study['id']}/queue/me", p1).status_code == 200
    assert api.get(f"/studies/{w.study['id']}/queue/me", p2).json()["status"] == "ready"
    assert api.delete(f"/studies/{w.study['id']}/queue/me", p1).status_code == 404


def test_join_refused_outside_study_dates(api: Api) -> None:
    w = make_world(api, on_the_fly_allowed=True)
    api.patch(f"/studies/{w.study['id']}", w.researcher,
              json={"start_date": iso(now() + timedelta(days=1)), "end_date": iso(now() + timedelta(days=2))})
    response = api.post(f"/studies/{w.study['id']}/join", register(api))
    assert response.status_code == 409 and "not started" in response.json()["detail"]


def test_queue_events_push_the_call_over_sse(api: Api) -> None:
    import json as jsonlib

    w = make_world(api, on_the_fly_allowed=True)
    first, second = register(api, "first@example.org"), register(api, "second@example.org")
    offered = api.post(f"/studies/{w.study['id']}/join", first).json()
    session_id = api.post(f"/appointments/{offered['appointment']['id']}/begin", first).json()["session_id"]
    api.post(f"/studies/{w.study['id']}/join", second)
    events = []
    with api.client.stream("GET", f"/api/v1/studies/{w.study['id']}/queue/events",
                           headers={"Authorization": f"Bearer {second}"}) as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        for line in stream.iter_lines():
            if line.startswith("data: "):
                events.append(jsonlib.loads(line[6:]))
                if len(events) == 1:
                    assert events[0]["status"] == "waiting" and events[0]["position"] == 1
                    api.post(f"/sessions/{session_id}/end", first)
                elif events[-1]["status"] == "ready":
                    break
            assert len(events) < 10
    assert events[-1]["appointment"]["slot"]["on_the_fly"]
    never_joined = register(api, "third@example.org")
    assert api.get(f"/studies/{w.study['id']}/queue/events", never_joined).status_code == 404


def test_concurrent_joins_offer_the_one_robot_once(api: Api) -> None:
    from concurrent.futures import ThreadPoolExecutor

    w = make_world(api, on_the_fly_allowed=True)
    tokens = [register(api, f"rush{i}@example.org") for i in range(6)]
    with ThreadPoolExecutor(max_workers=6) as pool:
        answers = list(pool.map(lambda t: api.post(f"/studies/{w.study['id']}/join", t), tokens))
    assert all(a.status_code == 200 for a in answers), [a.text for a in answers]
    states = [api.get(f"/studies/{w.study['id']}/queue/me", t).json() for t in tokens]
    assert [s["status"] for s in states].count("ready") == 1
    assert sorted(s["position"] for s in states if s["status"] == "waiting") == [1, 2, 3, 4, 5]
