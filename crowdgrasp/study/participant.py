"""One bot participant of a simulated study: signs up, books a slot or queues on the fly, begins its
session and teleoperates over rosbridge until its time is up, then ends the session.

Everything goes through the platform's public REST API and the robot's rosbridge link, with the MAC
the backend issued: what a person's browser does, without the browser.
"""

from __future__ import annotations

import logging
import random
import threading
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np

from crowdgrasp.study.bot import OPEN_GAP, RobotParticipant, TableObject, identify
from crowdgrasp.study.crowd_labels import PLAIN_NAMES, CrowdLabeller

log = logging.getLogger(__name__)

PASSWORD = "a-bot-password"
# no new pickup starts with less than this left in the session (one cut short by the end is posted unlabelled)
CYCLE_RESERVE_S = 10.0


@dataclass
class Tally:
    """What one participant did, for the progress bar and the consistency checks."""

    attempts: int = 0
    captured: int = 0
    labels: list[dict[str, str]] = field(default_factory=list)  # grasp_id, text, kind, meant
    placements: int = 0  # objects carried to the highlighted section and let go
    placement_hits: int = 0  # of those, the ones the robot reported inside it before the bot moved on
    session_id: int | None = None
    route: str = ""  # "slot" or "queue"
    done: bool = False
    error: str | None = None


def checked(answer: httpx.Response) -> httpx.Response:
    """The answer if it is a success; otherwise RuntimeError with the request and the platform's ``detail``."""
    if answer.is_success:
        return answer
    try:
        detail = answer.json().get("detail")
    except ValueError:
        detail = answer.text[:300]
    raise RuntimeError(f"{answer.request.method} {answer.request.url.path}: {answer.status_code} {detail}")


def _robot_address(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    return parts.hostname or "127.0.0.1", parts.port or (443 if parts.scheme == "wss" else 80)


class BotParticipant(threading.Thread):
    """A participant in its own thread; ``stop`` asks it to end its session (or leave the queue) now."""

    def __init__(self, api_url: str, number: int, seed: int, stop: threading.Event, run_tag: str) -> None:
        super().__init__(daemon=True, name=f"bot-{number}")
        self.api_url, self.number, self.stop = api_url, number, stop
        self.email = f"bot{number}-{run_tag}@bots.example.org"
        self.rng = np.random.default_rng(seed)
        self.choices = random.Random(seed)
        self.labeller = CrowdLabeller(seed)
        self.tally = Tally()
        self.registered = threading.Event()
        # set by the researcher's side before ``go``: the study, and the slot to book (None: queue)
        self.study_id = 0
        self.slot: dict[str, Any] | None = None
        self.go = threading.Event()

    # -- the participant's day ---------------------------------------------------------------------
    def run(self) -> None:
        client = httpx.Client(base_url=f"{self.api_url}/api/v1", timeout=30)
        try:
            # signing up first: a crowd of sign-ups (password hashing) must not eat into the first slot
            checked(client.post("/auth/register", json={"email": self.email, "password": PASSWORD,
                                                        "display_name": f"Bot {self.number}"}))
            self.registered.set()
            while not self.go.wait(0.5):
                if self.stop.is_set():
                    return
            self.tally.route = "slot" if self.slot else "queue"
            start = self._book_and_begin(client) if self.slot else self._queue_and_begin(client)
            if start is None:
                return
            self.tally.session_id = start["session_id"]
            ends_at = datetime.fromisoformat(start["ends_at"]) if start.get("ends_at") else None
            self._teleoperate(start, ends_at)
            if self.stop.is_set():  # the study's time is up before the session's: end it now
                client.post(f"/sessions/{start['session_id']}/end", json={"reason": "the simulated study ended"})
            elif ends_at is not None:  # let the time run out, as most people do
                self.stop.wait(max(0.0, (ends_at - datetime.now(UTC)).total_seconds()))
        except Exception as exc:  # noqa: BLE001 - one participant's failure is reported, the study goes on
            log.warning("bot %d (%s): %s", self.number, self.email, exc)
            self.tally.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.registered.set()
            self.tally.done = True
            client.close()

    def _book_and_begin(self, client: httpx.Client) -> dict[str, Any] | None:
        assert self.slot is not None
        answer = client.post(f"/slots/{self.slot['id']}/book")
        if answer.status_code == 409:  # too late for it (a slow start): queue instead, as a person would
            log.info("bot %d: %s; joining the queue", self.number, answer.text[:200])
            self.tally.route = "queue"
            return self._queue_and_begin(client)
        appointment = checked(answer).json()
        wait = (datetime.fromisoformat(self.slot["start"]) - datetime.now(UTC)).total_seconds()
        if self.stop.wait(max(0.0, wait) + 0.5):
            client.delete(f"/appointments/{appointment['id']}")
            return None
        return self._begin(client, appointment["id"])

    def _queue_and_begin(self, client: httpx.Client) -> dict[str, Any] | None:
        # people arrive over the first minutes, not all at once
        if self.stop.wait(self.choices.uniform(0, 20)):
            return None
        place = checked(client.post(f"/studies/{self.study_id}/join")).json()
        while place["status"] != "ready":
            if place["status"] not in ("waiting", "ready"):
                raise RuntimeError(f"the queue turned me away: {place['status']} ({place.get('note')})")
            if self.stop.wait(1.0):
                client.delete(f"/studies/{self.study_id}/queue/me")
                return None
            place = checked(client.get(f"/studies/{self.study_id}/queue/me")).json()
        return self._begin(client, place["appointment"]["id"])

    def _begin(self, client: httpx.Client, appointment_id: int) -> dict[str, Any]:
        # the robot may still be finishing the session before (its participant ending it): try a few times
        for _ in range(20):
            answer = client.post(f"/appointments/{appointment_id}/begin")
            if answer.status_code != 409 or "busy" not in answer.text:
                return dict(checked(answer).json())
            if self.stop.wait(1.0):
                break
        return dict(checked(answer).json())

    # -- at the robot --------------------------------------------------------------------------------
    def _teleoperate(self, start: dict[str, Any], ends_at: datetime | None) -> None:
        host, port = _robot_address(start["robot_url"])
        robot = RobotParticipant(port, start["auth"], host=host)
        failed: list[np.ndarray] = []
        try:
            while not self.stop.is_set() and robot.connected:
                left = (ends_at - datetime.now(UTC)).total_seconds() if ends_at else float("inf")
                if left < CYCLE_RESERVE_S:
                    break
                self._one_cycle(robot, failed)
        finally:
            robot.close()

    def _choose(self, found: list[TableObject], failed: list[np.ndarray]) -> TableObject | None:
        """A graspable object, not where earlier tries failed; compact ones first, as people pick the easy ones."""
        found = [o for o in found if o.within_reach()]
        fresh = [o for o in found if o.graspable()
                 and all(np.linalg.norm(o.centroid[:2] - spot[:2]) > 0.05 for spot in failed)]
        if not fresh:
            failed.clear()  # everything was tried once: try again
            fresh = [o for o in found if o.graspable()]
        if not fresh:
            return None
        compact = [o for o in fresh if o.length < 0.1] or fresh
        return self.choices.choice(compact)

    def _one_cycle(self, robot: RobotParticipant, failed: list[np.ndarray]) -> None:
        target = self._choose(robot.objects_on_table(self.rng), failed)
        if target is None:
            log.info("bot %d sees nothing graspable on the table", self.number)
            self.stop.wait(2.0)
            return
        side = "l" if target.centroid[1] > 0 else "r"
        # fingers across the object's narrow side; a round one is gripped straight
        yaw = target.yaw if target.length - target.width > 0.02 else 0.0
        self.tally.attempts += 1
        try:
            captured = robot.try_pick(side, target.centroid, target.grip_height(), yaw=yaw)
        except AssertionError as exc:  # a move or the robot's report did not come: let go, try another
            log.info("bot %d: pickup attempt failed: %s", self.number, exc)
            robot.grip(side, OPEN_GAP)
            captured = None
        if captured is None:
            failed.append(target.centroid)
            return
        self.tally.captured += 1
        believed = PLAIN_NAMES.get(identify(target), "thing")
        label = self.labeller.label(believed)
        grasp_id = captured.get("grasp_id")
        section = 0
        if label.text:
            answer = robot.label(label.text, grasp_id)
            if not answer.get("success"):
                log.info("bot %d: the label was refused: %s", self.number, answer)
            # the answer names the newly highlighted section; the latched topic may not have caught up yet
            section = int(answer.get("highlighted_section") or 0)
        self.tally.labels.append({"grasp_id": str(grasp_id), "text": label.text, "kind": label.kind, "meant": label.meant})
        # unlabelled, no section is highlighted for it: wherever there is room, as a person would
        section = section or self.choices.randint(1, 6)
        self.tally.placements += 1
        try:
            placed = robot.place_in_section(side, section, target.grip_height(), yaw=yaw)
        except AssertionError as exc:
            log.info("bot %d: placement failed: %s", self.number, exc)
            robot.grip(side, OPEN_GAP)
            placed = None
        if placed is not None:
            self.tally.placement_hits += int(bool(placed.get("hit")))
