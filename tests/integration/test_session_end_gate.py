"""Control ends when the session ends: the bridge's gate against the real backend and database.

A rosbridge server with the bridge's ``SessionGate`` (what ``Bridge`` wires up) talks to the real app
under uvicorn: a MAC of an ended session is refused on connect (control and watch), an old MAC cannot
take the robot from the next participant, the backend's end reaches a connected controller at once
(with a latency benchmark in the output), also from other backend processes and across a backend
restart.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from backend.main import create_app
from tests.backend.conftest import Api, World, _truncate, live_slot, make_settings, make_world, register
from tests.integration.live_backend import BackendProcesses, LiveBackend

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridge"))
from bridge_helpers import LoopThread, wait_for  # noqa: E402

from robot_bridge.auth import compute_mac  # noqa: E402
from robot_bridge.config import BridgeConfig  # noqa: E402
from robot_bridge.connection import ClientConnection as BridgeClient  # noqa: E402
from robot_bridge.graph import LocalGraph  # noqa: E402
from robot_bridge.server import RosbridgeServer  # noqa: E402
from robot_bridge.session_watch import GateTimings, SessionGate  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

GRIPPER = "/l_gripper_controller/command"
RESET = "/crowdgrasp/reset_table"
DEADLINE_S = 10.0  # generous: CI is a busy machine; the benchmark prints what it really takes


@dataclass
class GatedRobot:
    """One robot's rosbridge server with the session gate, and what reached the robot from whom."""

    loop: LoopThread
    server: RosbridgeServer
    gate: SessionGate
    port: int
    commands: list[tuple[str, str]] = field(default_factory=list)  # (what, the sender's MAC rand)
    stop_watch: asyncio.Event = field(default_factory=asyncio.Event)
    watch: asyncio.Task[None] | None = None

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def controller_rand(self) -> str | None:
        controller = self.server.controller
        return controller.grant.rand if controller is not None and controller.grant is not None else None


def _start_robot(robot: dict, backend_url: str) -> GatedRobot:
    loop = LoopThread()
    graph = LocalGraph()
    config = BridgeConfig(robot_id=str(robot["id"]), secret=robot["secret"])
    gate = SessionGate(backend_url, robot["token"], GateTimings(check_timeout_s=5, watch_wait_s=5,
                                                                  retry_initial_s=0.1, retry_max_s=0.5))
    server = RosbridgeServer(graph, config.robot_id, config.secret, publish_topics=config.publish_allow_list(), gate=gate)
    gate.server = server
    gated = GatedRobot(loop, server, gate, port=0)

    def on_gripper(msg: dict[str, Any], client: BridgeClient) -> None:
        gated.commands.append(("gripper", client.grant.rand if client.grant else "?"))

    async def reset(args: dict[str, Any], client: BridgeClient) -> dict[str, Any]:
        gated.commands.append(("reset", client.grant.rand if client.grant else "?"))
        return {"success": True, "message": "reset"}

    graph.add_topic(GRIPPER, "pr2_controllers_msgs/Pr2GripperCommand", on_publish=on_gripper)
    graph.add_service(RESET, "std_srvs/Trigger", reset)
    gated.port = loop.run(server.start("127.0.0.1", 0))

    async def start_watch() -> asyncio.Task[None]:
        return asyncio.get_running_loop().create_task(gate.run(gated.stop_watch))

    gated.watch = loop.run(start_watch())
    return gated


def _stop_robot(gated: GatedRobot) -> None:
    async def stop() -> None:
        gated.stop_watch.set()
        if gated.watch is not None:
            await gated.watch
        await gated.server.close()

    gated.loop.run(stop(), timeout=30)
    gated.loop.close()


@pytest.fixture
def world(database_url: str, tmp_path: Path) -> Iterator[tuple[Api, World, LiveBackend]]:
    from fastapi.testclient import TestClient

    _truncate(database_url)
    app = create_app(make_settings(database_url, tmp_path), run_reaper=False)
    live = LiveBackend(app)
    live.start()
    with TestClient(app) as client:
        client.cookies.clear()
        api = Api(client, app.state.settings, app)
        yield api, make_world(api), live
    if live.server is not None and not live.server.should_exit:
        live.stop()


def _begin(api: Api, w: World, participant: str, seconds_left: float = 600) -> dict:
    response = api.post(f"/appointments/{live_slot(api, w, participant, seconds_left=seconds_left)}/begin", participant)
    assert response.status_code == 200, response.text
    return response.json()


def _auth(fields: dict) -> str:
    return json.dumps({"op": "auth", **fields})


def _authenticated(gated: GatedRobot, fields: dict) -> ClientConnection:
    ws = connect(gated.url, open_timeout=5)
    ws.send(_auth(fields))
    assert wait_for(lambda: any(c.grant is not None and c.grant.rand == fields["rand"] for c in gated.server.clients),
                    timeout=DEADLINE_S), "the bridge did not accept the MAC"
    return ws


def _refused(gated: GatedRobot, fields: dict) -> str:
    """Connect with the MAC; the refusal's status message (the socket must be closed after it)."""
    with connect(gated.url, open_timeout=5) as ws:
        ws.send(_auth(fields))
        status = json.loads(ws.recv(timeout=DEADLINE_S))
        assert status["op"] == "status" and status["level"] == "error", status
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
        return str(status["msg"])


def _revoked(ws: ClientConnection, timeout: float = DEADLINE_S, told: list[float] | None = None) -> str:
    """Wait for the revocation's status (``told`` gets the moment it came), then the close."""
    status = json.loads(ws.recv(timeout=timeout))
    if told is not None:
        told.append(time.monotonic())
    assert status["op"] == "status" and "has ended on the server" in status["msg"], status
    with pytest.raises(ConnectionClosed):
        ws.recv(timeout=5)
    return str(status["msg"])


def _benchmark(what: str, spans: list[tuple[float, float, float]]) -> str:
    """Milliseconds from the end request to the controller's status, and from its answer (the commit)."""
    whole = [told - asked for asked, _, told in spans]
    after = [told - answered for _, answered, told in spans]
    return (f"\nBENCHMARK session end -> controller told ({what}), over {len(spans)}: from the end request "
            f"median {statistics.median(whole) * 1000:.0f} ms, max {max(whole) * 1000:.0f} ms; from its answer "
            f"median {statistics.median(after) * 1000:.0f} ms, max {max(after) * 1000:.0f} ms")


def _end(api: Api, token: str, session_id: int, **body: str) -> None:
    response = api.post(f"/sessions/{session_id}/end", token, json=body or None)
    assert response.status_code == 200 and response.json()["status"] == "ended", response.text


def _watched(gated: GatedRobot, rand: str) -> bool:
    """Whether the bridge's held-open watch request carries this MAC."""
    return wait_for(lambda: rand in gated.gate.watching, timeout=DEADLINE_S)


def test_an_ended_sessions_mac_is_refused_on_reconnect(world: tuple[Api, World, LiveBackend]) -> None:
    api, w, live = world
    participant = register(api)
    started = _begin(api, w, participant)
    watch = api.post(f"/sessions/{started['session_id']}/watch", w.researcher).json()["auth"]
    gated = _start_robot(w.robot, live.url)
    try:
        controller, watcher = _authenticated(gated, started["auth"]), _authenticated(gated, watch)
        assert gated.controller_rand() == started["auth"]["rand"]
        assert _watched(gated, started["auth"]["rand"]) and _watched(gated, watch["rand"])
        _end(api, participant, started["session_id"])
        for ws, level in ((controller, "control"), (watcher, "watch")):
            assert _revoked(ws).endswith(f"(the participant ended it): {level} revoked")
        assert gated.server.controller is None
        # at once, with the same MACs: refused, naming why (control and watch)
        for fields in (started["auth"], watch):
            msg = _refused(gated, fields)
            assert "has ended (the participant ended it)" in msg and "no longer gives control or watch" in msg, msg
        # the backend goes away: the bridge still remembers those MACs are over
        live.stop()
        for fields in (started["auth"], watch):
            assert "has ended" in _refused(gated, fields)
        assert gated.server.controller is None and gated.commands == []
    finally:
        _stop_robot(gated)


def test_an_old_mac_cannot_take_the_robot_from_the_next_participant(world: tuple[Api, World, LiveBackend]) -> None:
    api, w, live = world
    first, second = register(api, "first@example.org"), register(api, "second@example.org")
    old = _begin(api, w, first, seconds_left=900)
    # a researcher removes the first participant before they ever reached this bridge: only the
    # on-connect question to the backend can tell their MAC is over
    _end(api, w.researcher, old["session_id"], reason="left the room")
    new = _begin(api, w, second, seconds_left=600)
    gated = _start_robot(w.robot, live.url)
    try:
        assert "a researcher ended it: left the room" in _refused(gated, old["auth"])
        rightful = _authenticated(gated, new["auth"])
        assert gated.controller_rand() == new["auth"]["rand"]
        # while the second participant is in control, the old MAC is refused as ended, not as "busy"
        assert "has ended" in _refused(gated, old["auth"])
        # the second participant drops for a moment (a flaky network) ...
        rightful.close()
        assert wait_for(lambda: gated.server.controller is None)
        # ... and the old MAC tries to take the robot meanwhile: a table reset and a gripper command
        with connect(gated.url, open_timeout=5) as intruder:
            intruder.send(_auth(old["auth"]))
            intruder.send(json.dumps({"op": "call_service", "id": "r", "service": RESET}))
            intruder.send(json.dumps({"op": "advertise", "topic": GRIPPER, "type": "pr2_controllers_msgs/Pr2GripperCommand"}))
            intruder.send(json.dumps({"op": "publish", "topic": GRIPPER, "msg": {"position": 0.0, "max_effort": 50}}))
            status = json.loads(intruder.recv(timeout=DEADLINE_S))
            assert "has ended" in status["msg"], status
            with pytest.raises(ConnectionClosed):
                while True:
                    intruder.recv(timeout=5)
        # the rightful participant comes back and has the robot
        back = _authenticated(gated, new["auth"])
        assert gated.controller_rand() == new["auth"]["rand"]
        back.send(json.dumps({"op": "call_service", "id": "r2", "service": RESET}))
        assert json.loads(back.recv(timeout=DEADLINE_S))["result"] is True
        assert gated.commands == [("reset", new["auth"]["rand"])]
        back.close()
    finally:
        _stop_robot(gated)


def test_a_mac_the_backend_never_issued_is_bounded_by_its_end(world: tuple[Api, World, LiveBackend]) -> None:
    """The maintenance case (a script holding the shared secret): the backend answers 404; the MAC works
    until its end, and the watch leaves it alone."""
    api, w, live = world
    gated = _start_robot(w.robot, live.url)
    try:
        now = int(time.time())
        dest = f"robot:{w.robot['id']}"
        fields = {"client": "maintenance", "dest": dest, "rand": "maintenance-1", "t": now, "level": "control",
                  "end": now + 60}
        fields["mac"] = compute_mac(w.robot["secret"], "maintenance", dest, "maintenance-1", now, "control", now + 60)
        ws = _authenticated(gated, fields)
        assert gated.controller_rand() == "maintenance-1"
        time.sleep(0.5)
        assert "maintenance-1" not in gated.gate.watching and gated.controller_rand() == "maintenance-1"
        ws.close()
    finally:
        _stop_robot(gated)


def test_the_backends_end_reaches_a_connected_controller_at_once(world: tuple[Api, World, LiveBackend]) -> None:
    api, w, live = world
    participant = register(api)
    gated = _start_robot(w.robot, live.url)
    spans: list[tuple[float, float, float]] = []
    try:
        for _ in range(5):
            started = _begin(api, w, participant)
            ws = _authenticated(gated, started["auth"])
            assert _watched(gated, started["auth"]["rand"])
            time.sleep(0.2)  # the watch request is held by the backend, not just sent
            asked = time.monotonic()
            _end(api, w.researcher, started["session_id"])
            answered, told = time.monotonic(), []  # type: ignore[var-annotated]
            _revoked(ws, told=told)
            spans.append((asked, answered, told[0]))
            assert gated.server.controller is None
    finally:
        _stop_robot(gated)
    print(_benchmark(f"{api.settings.sqlalchemy_url.split(':')[0]}, the same backend process", spans))
    assert max(told - asked for asked, _, told in spans) < DEADLINE_S


def test_ends_reach_the_bridge_from_other_processes_and_across_a_backend_restart(
        world: tuple[Api, World, LiveBackend], tmp_path: Path) -> None:
    """The bridge watches through ``uvicorn --workers 2`` (processes of their own) while the test process
    ends the sessions: the news crosses processes through the change feed. Then the backend is
    stopped, a session ends meanwhile, and the bridge's first watch after the restart revokes it."""
    api, w, _ = world
    participant = register(api)
    backend = BackendProcesses(api.settings.sqlalchemy_url, tmp_path / "workers")
    (tmp_path / "workers").mkdir()
    backend.start()
    gated = _start_robot(w.robot, backend.url)
    try:
        spans: list[tuple[float, float, float]] = []
        for _ in range(3):
            started = _begin(api, w, participant)
            ws = _authenticated(gated, started["auth"])
            assert _watched(gated, started["auth"]["rand"])
            time.sleep(0.3)
            asked = time.monotonic()
            _end(api, participant, started["session_id"])
            answered, told = time.monotonic(), []  # type: ignore[var-annotated]
            _revoked(ws, told=told)
            spans.append((asked, answered, told[0]))
        print(_benchmark(f"{api.settings.sqlalchemy_url.split(':')[0]}, ended in another process than the "
                         "uvicorn --workers 2 that the bridge watches through", spans))

        started = _begin(api, w, participant)
        ws = _authenticated(gated, started["auth"])
        assert _watched(gated, started["auth"]["rand"])
        backend.stop()
        _end(api, participant, started["session_id"])  # while the bridge cannot hear it
        time.sleep(1.0)
        assert gated.controller_rand() == started["auth"]["rand"]  # unreachable: the MAC's end bounds it
        backend.start()
        assert "the participant ended it" in _revoked(ws, timeout=30)
        assert "has ended" in _refused(gated, started["auth"])
    finally:
        _stop_robot(gated)
        backend.stop()
