"""The endpoints the researcher dashboard needs: slot patterns with dry runs and bookings, live sessions
with watch-level MACs and ending with a reason, grasp filters and paging, users paging, robot health
with the bridges' heartbeats, the merge classifier's rules and the models' grasp figures."""

from __future__ import annotations

import asyncio
import socket
import time
import uuid
from datetime import date, datetime, timedelta
from zoneinfo import ZoneInfo

from backend.api.routes.robots import probe_bridge
from backend.models import Grasp, ObjectModelRow, Role
from backend.services import accounts
from backend.services.object_models import grasp_stats
from robot_bridge.auth import compute_mac
from tests.backend.conftest import (
    Api,
    World,
    live_slot,
    make_condition,
    make_robot,
    make_study,
    now,
    table_counts,
)

_UNUSABLE_HASH = "!"  # no password verifies against it: these accounts log in by token only


def account(api: Api, role: str = "participant", email: str | None = None, display_name: str = "") -> str:
    """A user and a login token, written directly: the login path has its own tests, and skipping its
    password hashing keeps these tests fast."""
    with api.session() as db:
        user = accounts.create_user(db, email or f"{role}-{uuid.uuid4().hex[:8]}@example.org", None, Role(role),
                                    display_name, password_hash=_UNUSABLE_HASH)
        token, _ = accounts.issue_login_token(db, user, api.settings)
        db.commit()
    return token


def fast_world(api: Api, **study_fields: object) -> World:
    """conftest's ``make_world`` with accounts made by :func:`account`."""
    admin, researcher = account(api, "admin"), account(api, "researcher")
    robot = make_robot(api, admin)
    study = make_study(api, researcher, **study_fields)
    return World(admin, researcher, robot, study, make_condition(api, researcher, study["id"], robot["id"]))


def live_world(api: Api, display_name: str = "") -> tuple[World, str, int]:
    """A world with a participant whose session is live now."""
    w = fast_world(api)
    p = account(api, display_name=display_name)
    session_id = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()["session_id"]
    return w, p, session_id


def _next_weekday(weekday: int, after_days: int = 2) -> date:
    day = (now() + timedelta(days=after_days)).date()
    while day.weekday() != weekday:
        day += timedelta(days=1)
    return day


def test_a_weekly_pattern_previews_conflicts_then_creates_all_or_nothing(api: Api) -> None:
    w = fast_world(api, session_minutes=20)
    monday = _next_weekday(0)
    pattern = {"from_date": monday.isoformat(), "to_date": (monday + timedelta(days=6)).isoformat(),
               "weekdays": [0, 2], "day_start": "09:00", "day_end": "10:05", "timezone": "Europe/Berlin",
               "gap_minutes": 0}
    body = {"condition_id": w.condition["id"], "pattern": pattern}
    path = f"/studies/{w.study['id']}/slots"
    # A slot already on the robot at Wednesday 09:30 Berlin time (08:30 UTC in winter, 07:30 in summer).
    berlin = ZoneInfo("Europe/Berlin")
    wednesday_0930 = datetime.combine(monday + timedelta(days=2), datetime.min.time()).replace(
        hour=9, minute=30, tzinfo=berlin)
    existing = api.post(path, w.researcher, json={"condition_id": w.condition["id"],
                                                  "starts": [wednesday_0930.isoformat()]}).json()[0]
    before = table_counts(api)

    preview = api.post(f"{path}?dry_run=true", w.researcher, json=body)
    assert preview.status_code == 200, preview.text
    slots = preview.json()
    assert len(slots) == 6  # 09:00, 09:20, 09:40 on Monday and Wednesday; 10:00 would end after 10:05
    first = datetime.fromisoformat(slots[0]["start"])
    assert first.astimezone(berlin).strftime("%a %H:%M") == "Mon 09:00"
    conflicts = [s for s in slots if s["conflict"]]
    assert len(conflicts) == 2  # Wednesday 09:20 and 09:40 overlap the 09:30 slot
    assert all(f"overlaps slot {existing['id']} on robot {w.robot['id']}" in s["conflict"] for s in conflicts)
    assert table_counts(api) == before  # a dry run stores nothing

    refused = api.post(path, w.researcher, json=body)
    assert refused.status_code == 409 and conflicts[0]["start"][:16] in refused.json()["detail"]
    assert table_counts(api) == before

    assert api.delete(f"/slots/{existing['id']}", w.researcher).status_code == 200
    created = api.post(path, w.researcher, json=body)
    assert created.status_code == 201 and len(created.json()) == 6

    past = api.post(f"{path}?dry_run=true", w.researcher, json={
        "condition_id": w.condition["id"], "starts": [(now() - timedelta(hours=1)).isoformat(),
                                                      (now() + timedelta(days=90)).isoformat()]}).json()
    assert "in the past" in past[0]["conflict"] and "outside the study's dates" in past[1]["conflict"]
    bad_zone = api.post(path, w.researcher, json={**body, "pattern": {**pattern, "timezone": "Mars/Olympus"}})
    assert bad_zone.status_code == 422 and bad_zone.json()["detail"].startswith("pattern.timezone")
    backwards = api.post(path, w.researcher, json={**body, "pattern": {**pattern, "day_end": "08:00"}})
    assert backwards.status_code == 422 and "day_end" in backwards.json()["detail"]
    two = api.post(path, w.researcher, json={**body, "starts": [now().isoformat()]})
    assert two.status_code == 422 and "exactly one" in two.json()["detail"]


def test_staff_see_who_booked_each_slot(api: Api) -> None:
    w = fast_world(api)
    start = now() + timedelta(hours=3)
    slot = api.post(f"/studies/{w.study['id']}/slots", w.researcher,
                    json={"condition_id": w.condition["id"], "starts": [start.isoformat()]}).json()[0]
    p = account(api, email="booker@example.org", display_name="Booker")
    appointment = api.post(f"/slots/{slot['id']}/book", p).json()
    listed = api.get(f"/studies/{w.study['id']}/slots", w.researcher).json()[0]
    assert listed["booked"] and listed["condition_id"] == w.condition["id"]
    assert listed["bookings"] == [{"appointment_id": appointment["id"], "user_id": appointment["user_id"],
                                   "display_name": "Booker", "email": "booker@example.org", "status": "booked"}]
    assert api.delete(f"/appointments/{appointment['id']}", w.researcher).status_code == 200
    listed = api.get(f"/studies/{w.study['id']}/slots", w.researcher).json()[0]
    assert not listed["booked"] and listed["bookings"][0]["status"] == "cancelled"


def test_live_sessions_are_watched_with_a_watch_mac_and_ended_with_a_reason(api: Api) -> None:
    w, p, session_id = live_world(api, display_name="Pat")
    live = api.get(f"/sessions?status=live&study_id={w.study['id']}", w.researcher)
    assert live.status_code == 200, live.text
    [item] = live.json()
    assert (item["id"], item["participant"], item["condition"], item["robot"], item["robot_id"]) == (
        session_id, "Pat", w.condition["name"], w.robot["name"], w.robot["id"])
    assert 0 < item["seconds_left"] <= 600 and item["score"] == 0 and item["grasp_count"] == 0

    watch = api.post(f"/sessions/{session_id}/watch", w.researcher)
    assert watch.status_code == 200, watch.text
    auth = watch.json()["auth"]
    assert auth["level"] == "watch" and watch.json()["robot_url"] == w.robot["bridge_url"]
    assert auth["mac"] == compute_mac(w.robot["secret"], auth["client"], auth["dest"], auth["rand"], auth["t"],
                                      auth["level"], auth["end"])
    assert api.post(f"/sessions/{session_id}/watch", p).status_code == 403  # participants never watch

    too_long = api.post(f"/sessions/{session_id}/end", w.researcher, json={"reason": "x" * 251})
    assert too_long.status_code == 422
    ended = api.post(f"/sessions/{session_id}/end", w.researcher, json={"reason": "the participant left"})
    assert ended.status_code == 200
    assert ended.json()["end_reason"] == "ended_by_researcher: the participant left"
    assert api.get("/sessions?status=live", w.researcher).json() == []
    assert api.get("/sessions?status=ended", w.researcher).json()[0]["seconds_left"] is None
    assert api.post(f"/sessions/{session_id}/watch", w.researcher).status_code == 409


def test_grasps_filter_by_capture_time_label_success_and_page(api: Api) -> None:
    w, p, session_id = live_world(api)
    base = now() - timedelta(hours=10)
    with api.session() as db:
        for i in range(6):
            db.add(Grasp(session_id=session_id, study_id=w.study["id"], robot_id=w.robot["id"],
                         captured_at=base + timedelta(hours=i), raw_label="Mug" if i % 2 else "bowl",
                         cloud_sha256="0" * 64, cloud_format="pcd", cloud_points=10, cloud_has_color=False,
                         success=i != 5, extra={}))
        db.commit()
    since = (base + timedelta(hours=2)).isoformat()
    until = (base + timedelta(hours=5)).isoformat()
    window = api.get("/grasps", w.researcher, params={"since": since, "until": until}).json()
    assert window["total"] == 3
    assert api.get("/grasps", w.researcher, params={"label": "mug", "success": "true"}).json()["total"] == 2
    page = api.get("/grasps", w.researcher, params={"limit": 4, "offset": 4}).json()
    assert page["total"] == 6 and len(page["items"]) == 2 and page["offset"] == 4
    naive = api.get("/grasps", w.researcher, params={"since": "2026-01-01T00:00:00"})
    assert naive.status_code == 422 and "timezone" in str(naive.json()["detail"])


def test_users_are_paged_and_searched(api: Api) -> None:
    admin = account(api, "admin", "boss@example.org")
    for i in range(3):
        account(api, email=f"walker{i}@example.org")
    page = api.get("/users", admin, params={"q": "WALKER", "limit": 2}).json()
    assert page["total"] == 3 and [u["email"] for u in page["items"]] == ["walker0@example.org", "walker1@example.org"]
    assert api.get("/users", admin, params={"q": "walker", "offset": 2}).json()["items"][0]["email"] == "walker2@example.org"
    assert api.get("/users", admin, params={"role": "admin"}).json()["total"] == 1
    assert api.get("/users", admin, params={"q": "%"}).json()["total"] == 0  # a literal percent sign, not a wildcard


def test_robot_health_combines_heartbeats_probes_and_the_last_grasp(api: Api) -> None:
    admin = account(api, "admin")
    researcher = account(api, "researcher")
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    closed_port = closed.getsockname()[1]
    closed.close()
    try:
        up = make_robot(api, admin, "up")
        api.patch(f"/robots/{up['id']}", admin, json={"bridge_url": f"ws://127.0.0.1:{listener.getsockname()[1]}"})
        down = make_robot(api, admin, "down")
        api.patch(f"/robots/{down['id']}", admin, json={"bridge_url": f"ws://127.0.0.1:{closed_port}"})
        beat = api.post("/robot/heartbeat", up["token"], json={"sim_rate_hz": 239.5, "spooled_records": 3,
                                                               "connected_clients": 2})
        assert beat.status_code == 200, beat.text
        assert api.post("/robot/heartbeat", researcher, json={}).status_code == 401
        assert api.post("/robot/heartbeat", up["token"], json={"spooled_records": -1}).status_code == 422
        health = {h["name"]: h for h in api.get("/robots/health", researcher).json()}
    finally:
        listener.close()
    assert health["up"]["reachable"] and health["up"]["sim_rate_hz"] == 239.5
    assert (health["up"]["spooled_records"], health["up"]["connected_clients"]) == (3, 2)
    assert 0 <= health["up"]["heartbeat_age_seconds"] < 60 and health["up"]["last_grasp_at"] is None
    assert not health["down"]["reachable"] and str(closed_port) in health["down"]["reachable_detail"]
    assert health["down"]["last_heartbeat_at"] is None
    assert api.get("/robots/health", account(api)).status_code == 403


def test_the_bridge_probe_leaves_the_event_loop_free() -> None:
    # A listener whose accept queue is full drops new SYNs: a connect to it hangs, as to a dead host.
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(0)
    port = listener.getsockname()[1]
    fillers = []
    for _ in range(3):
        filler = socket.socket()
        filler.setblocking(False)
        try:
            filler.connect(("127.0.0.1", port))
        except BlockingIOError:
            pass
        fillers.append(filler)

    async def scenario() -> tuple[float, int, tuple[bool, str]]:
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                await asyncio.sleep(0.01)
                ticks += 1

        task = asyncio.create_task(ticker())
        started = time.monotonic()
        result = await probe_bridge(f"ws://127.0.0.1:{port}", timeout_s=0.3)
        elapsed = time.monotonic() - started
        task.cancel()
        return elapsed, ticks, result

    try:
        elapsed, ticks, (reachable, why) = asyncio.run(scenario())
    finally:
        for sock in (*fillers, listener):
            sock.close()
    assert not reachable and "within 0.3 s" in why
    assert 0.25 < elapsed < 1.0 and ticks >= 10  # the loop kept running while the probe waited


def test_merge_classifier_detail_has_one_rule_per_leaf(api: Api) -> None:
    researcher = account(api, "researcher")
    detail = api.get("/merge-classifiers/default", researcher).json()
    leaves = detail["tree"].count("->")
    assert len(detail["rules"]) == leaves > 0
    assert all(r.startswith(("if ", "always ")) and (" merge (p=" in r or " reject (p=" in r) for r in detail["rules"])


def test_models_carry_their_grasp_figures(api: Api) -> None:
    w = fast_world(api)
    with api.session() as db:
        row = ObjectModelRow(study_id=w.study["id"], label="mug", blob_sha256="0" * 64, points=5, views=[], grasps=[
            {"attempts": 4, "successes": 2}, {"attempts": 2, "successes": 2}, {"attempts": 3, "successes": 3}])
        db.add(row)
        db.commit()
        model_id = row.id
    stats = api.get(f"/models/{model_id}", w.researcher).json()["grasp_stats"]
    assert stats == {"grasps": 3, "attempts": 9, "successes": 7, "success_rate": 7 / 9, "best_index": 2}
    assert grasp_stats([]) == {"grasps": 0, "attempts": 0, "successes": 0, "success_rate": None, "best_index": None}


def test_the_bridges_heartbeat_reaches_the_health_page(api: Api) -> None:
    import httpx

    from robot_bridge.heartbeat import StepRate, send_heartbeats

    admin = account(api, "admin")
    robot = make_robot(api, admin, "beating")
    steps = iter([0, 480, 960])
    clock = iter([10.0, 12.0, 14.0])
    rate = StepRate(lambda: next(steps), lambda: next(clock))
    reports: list[dict] = []

    async def beat_once() -> None:
        stop = asyncio.Event()

        def report() -> dict:
            reports.append({"sim_rate_hz": rate(), "spooled_records": 4, "connected_clients": 1})
            stop.set()  # one beat is enough here
            return reports[-1]

        await send_heartbeats("http://backend", robot["token"], 5.0, stop, report,
                              transport=httpx.ASGITransport(app=api.app))

    asyncio.run(beat_once())
    assert reports == [{"sim_rate_hz": 240.0, "spooled_records": 4, "connected_clients": 1}]
    [health] = [h for h in api.get("/robots/health", admin).json() if h["robot_id"] == robot["id"]]
    assert (health["sim_rate_hz"], health["spooled_records"], health["connected_clients"]) == (240.0, 4, 1)
    assert health["last_heartbeat_at"] is not None
