"""``POST /robot/grants/watch``: the long-poll a bridge holds open on its connected clients' MACs."""

from __future__ import annotations

import threading
import time

from tests.backend.conftest import Api, live_slot, make_robot, make_world, register


def _watch(api: Api, token: str, rands: list[str], wait_s: float = 0) -> dict:
    response = api.post("/robot/grants/watch", token, json={"rands": rands, "wait_s": wait_s})
    assert response.status_code == 200, response.text
    return {g["rand"]: g for g in response.json()["grants"]}


def test_the_watch_answers_at_once_for_what_is_not_live_and_waits_on_what_is(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    started = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()
    rand, robot = started["auth"]["rand"], w.robot["token"]
    states = _watch(api, robot, [rand, "never-issued"], wait_s=20)  # one unknown: answered at once
    assert states[rand]["status"] == "live" and states[rand]["session_id"] == started["session_id"]
    assert states["never-issued"] == {"rand": "never-issued", "status": "unknown", "session_id": None,
                                      "end_reason": None}
    t0 = time.monotonic()
    assert _watch(api, robot, [rand], wait_s=0.5)[rand]["status"] == "live"
    assert time.monotonic() - t0 >= 0.45  # all live: held for the wait
    other = make_robot(api, w.admin, "pr2-other")
    assert _watch(api, other["token"], [rand])[rand]["status"] == "unknown"  # another robot's MAC
    assert api.post("/robot/grants/watch", p, json={"rands": [rand]}).status_code == 401  # a user is no robot
    assert _watch(api, robot, []) == {}
    assert api.post("/robot/grants/watch", robot, json={"rands": ["r"] * 1001}).status_code == 422
    assert api.post("/robot/grants/watch", robot, json={"rands": [rand], "wait_s": 31}).status_code == 422


def test_a_held_watch_answers_when_the_session_ends(api: Api) -> None:
    w = make_world(api)
    p = register(api)
    started = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()
    rand = started["auth"]["rand"]
    answer: dict[str, dict] = {}
    held = threading.Thread(target=lambda: answer.update(_watch(api, w.robot["token"], [rand], wait_s=25)))
    held.start()
    time.sleep(0.5)
    assert held.is_alive() and not answer
    t0 = time.monotonic()
    api.post(f"/sessions/{started['session_id']}/end", w.researcher, json={"reason": "left the room"})
    held.join(15)
    assert not held.is_alive(), "the watch did not answer when the session ended"
    assert time.monotonic() - t0 < 10  # generous for a busy machine; the bridge tests print the latency
    assert answer[rand]["status"] == "ended" and answer[rand]["end_reason"] == "ended_by_researcher: left the room"
