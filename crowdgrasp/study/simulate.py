"""A whole study in a box: bot participants from booking to a recognition database.

``simulate`` creates a study (one condition per robot, slots over the next minutes, on-the-fly
participation), lets bot participants (``participant.BotParticipant``) book or queue and teleoperate
concurrently, then closes the loop as a researcher would on the dashboard: curate the labels with the
dashboard's suggestions, build models, evaluate, and fetch the study report.
"""

from __future__ import annotations

import logging
import math
import os
import random
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx

from crowdgrasp.stop_signals import StopSignals
from crowdgrasp.study.crowd_labels import plural
from crowdgrasp.study.participant import BotParticipant, Tally

log = logging.getLogger(__name__)

# the first slot starts this long after the study is made: every bot has booked by then
FIRST_SLOT_DELAY_S = 15.0
# a record is posted when labelled and placed, an unlabelled one 20 s after placement: wait that long for the last
RECORDS_GRACE_S = 40.0


@dataclass(frozen=True)
class SimulationPlan:
    participants: int
    minutes: int
    robots: int
    seed: int
    session_minutes: int
    bookers: int  # how many participants book a slot; the others join the on-the-fly queue


def plan(participants: int, minutes: int, robots: int, seed: int) -> SimulationPlan:
    """Sessions as long as lets everyone have a turn on the robots in the time (at least a minute, at
    most ten); about half the participants book slots, the rest queue, at most as many bookers as there
    are slots in the first half of the time, so the queue gets the robots for the second half."""
    session = max(1, min(10, (minutes * robots) // max(participants, 1)))
    slots_first_half = max(1, (minutes // 2) // session) * robots
    bookers = min(math.ceil(participants / 2), slots_first_half, participants)
    return SimulationPlan(participants, minutes, robots, seed, session, bookers)


# --- the platform ---------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for(check: Callable[[], bool], timeout: float, what: str, every: float = 0.5) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(every)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


@contextmanager
def own_platform(data_dir: Path, robots: int, seed: int | None) -> Iterator[str]:
    """``crowdgrasp serve --robots R`` in a subprocess (log in ``data_dir/serve.log``), up and every bridge
    listening; yields its URL and stops it (and so every child of it) on the way out, also on SIGTERM."""
    port, bridge_port = free_port(), free_port()
    while any(_port_taken(bridge_port + i) for i in range(robots)):
        bridge_port = free_port()
    data_dir.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "crowdgrasp.cli", "serve", "--port", str(port), "--bridge-port", str(bridge_port),
               "--data-dir", str(data_dir), "--robots", str(robots)]
    if seed is not None:
        command += ["--seed", str(seed)]
    log_file = open(data_dir / "serve.log", "ab")
    process = subprocess.Popen(command, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    # a SIGTERM must still run the clean-up below: handled here unless the caller handles it already
    previous = signal.getsignal(signal.SIGTERM)
    stops = StopSignals()
    if previous in (signal.SIG_DFL, None):
        stops.install(signal.SIGTERM)

    def up() -> bool:
        stops.exit_if_received()
        if process.poll() is not None:
            raise RuntimeError(f"crowdgrasp serve exited ({process.returncode}): see {data_dir / 'serve.log'}")
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=2).status_code != 200:
                return False
        except httpx.HTTPError:
            return False
        return all(_port_taken(bridge_port + i) for i in range(robots))

    try:
        wait_for(up, 180, "crowdgrasp serve and its simulated robots")
        yield url
    finally:
        if previous in (signal.SIG_DFL, None):
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)  # serve stops its worker and bridges itself
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                log.warning("crowdgrasp serve did not stop within 30 s: killing it")
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
        log_file.close()


def _port_taken(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def researcher_login(data_dir: Path) -> tuple[str, str]:
    """The seeded researcher's email and password from ``researcher-login.txt`` in the data dir."""
    path = data_dir / "researcher-login.txt"
    try:
        email, password = path.read_text().split()[:2]
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the researcher login ({exc}); pass --email and --password") from exc
    return email, password


def api_client(url: str, email: str, password: str) -> httpx.Client:
    client = httpx.Client(base_url=f"{url}/api/v1", timeout=60)
    answer = client.post("/auth/login", json={"email": email, "password": password})
    if answer.status_code != 200:
        raise ValueError(f"--email/--password: the login as {email} was refused: {answer.text[:200]}")
    return client


# --- the study ------------------------------------------------------------------------------------

def sim_robots(researcher: httpx.Client, count: int) -> list[dict[str, Any]]:
    """The first ``count`` simulated robots the platform has; ValueError naming --robots when it has fewer."""
    robots = [r for r in researcher.get("/robots").raise_for_status().json() if r.get("kind") == "sim"]
    if len(robots) < count:
        raise ValueError(f"--robots: the platform has {len(robots)} simulated robot(s), {count} asked for "
                         f"(start it with crowdgrasp serve --robots {count})")
    return list(robots[:count])


def create_study(researcher: httpx.Client, the_plan: SimulationPlan, robots: list[dict[str, Any]]) -> tuple[int, list[dict[str, Any]]]:
    """A study owned by the researcher, a condition per robot, back-to-back slots on each robot over the
    next minutes and on-the-fly participation; returns (study id, its slots, earliest first)."""
    now = datetime.now(UTC)
    first = now + timedelta(seconds=FIRST_SLOT_DELAY_S)
    study = researcher.post("/studies", json={
        "name": f"Simulated study {now:%Y-%m-%d %H:%M} ({the_plan.participants} bots)",
        "description": "Bot participants pick up the objects on the table, name them and put them in the "
                       "highlighted section (crowdgrasp study simulate).",
        "start_date": (now - timedelta(minutes=1)).isoformat(),
        "end_date": (now + timedelta(minutes=the_plan.minutes + 30)).isoformat(),
        "session_minutes": the_plan.session_minutes, "on_the_fly_allowed": True, "parallel_allowed": True,
        "repeatable": True,
    }).raise_for_status().json()
    per_robot = max(1, the_plan.minutes // the_plan.session_minutes)
    slots: list[dict[str, Any]] = []
    for robot in robots:
        condition = researcher.post(f"/studies/{study['id']}/conditions", json={
            "name": f"teleop on {robot['name']}", "interface": "teleop", "robot_id": robot["id"]}).raise_for_status().json()
        starts = [(first + timedelta(minutes=k * the_plan.session_minutes)).isoformat() for k in range(per_robot)]
        slots += researcher.post(f"/studies/{study['id']}/slots", json={
            "condition_id": condition["id"], "starts": starts}).raise_for_status().json()
    return int(study["id"]), sorted(slots, key=lambda s: (s["start"], s["robot_id"]))


# --- closing the loop -------------------------------------------------------------------------------

def wait_for_records(researcher: httpx.Client, study_id: int, expected: int, timeout: float = RECORDS_GRACE_S) -> int:
    """Grasp records of the study once ``expected`` have arrived (the bridges post them) or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while True:
        total = int(researcher.get("/grasps", params={"study_id": study_id, "limit": 1}).raise_for_status().json()["total"])
        if total >= expected or time.monotonic() > deadline:
            return total
        time.sleep(2)


def group_labels(groups: list[dict[str, Any]]) -> list[tuple[str, list[str], int | None]]:
    """The dashboard's label groups (``GET /studies/{id}/labels``) joined by their first suggestion:
    (leading label, every label of the group, the object a suggestion names or None). A label follows
    an existing object its suggestion names, or joins the label it resembles; the more used label leads
    a group, and of two used as often, the one suggested ("gluestick" joins "glue stick")."""
    parent: dict[str, str] = {g["raw_label"]: g["raw_label"] for g in groups}
    records = {g["raw_label"]: int(g["records"]) for g in groups}
    target_object: dict[str, int] = {}

    def root(label: str) -> str:
        while parent[label] != label:
            parent[label] = parent[parent[label]]
            label = parent[label]
        return label

    for group in groups:
        for suggestion in group["suggestions"]:
            if suggestion.get("object_id") is not None:
                target_object.setdefault(group["raw_label"], int(suggestion["object_id"]))
                break
            other = suggestion.get("name")
            if other in parent:
                a, b = root(group["raw_label"]), root(other)
                if a != b:
                    follower, leader = (b, a) if records[a] > records[b] else (a, b)
                    parent[follower] = leader
                break
    components: dict[str, list[str]] = {}
    for label in parent:
        components.setdefault(root(label), []).append(label)
    return [(leader, labels, next((target_object[label] for label in labels if label in target_object), None))
            for leader, labels in components.items()]


def curate(researcher: httpx.Client, study_id: int) -> dict[str, int]:
    """Accept the dashboard's suggestions (:func:`group_labels`): each group goes to the object its
    suggestion names, or to a new object named after its leading label (in the singular when the group
    has it). Returns how many labels were assigned and to how many objects."""
    components = group_labels(researcher.get(f"/studies/{study_id}/labels").raise_for_status().json())
    objects = {o["name"].lower(): int(o["id"]) for o in researcher.get("/objects").raise_for_status().json()}
    assigned = 0
    for leader, labels, object_id in components:
        name = leader.strip().lower()
        # an object is named in the singular when the group has it ("sugar box" over a more used "sugar boxes")
        name = next((n for n in (label.strip().lower() for label in labels) if plural(n) == name), name)
        object_id = object_id if object_id is not None else objects.get(name)
        body: dict[str, Any] = {"raw_labels": labels}
        if object_id is not None:
            body["object_id"] = object_id
        else:
            body["new_object_name"] = name
        answer = researcher.post(f"/studies/{study_id}/labels/assign", json=body)
        if answer.status_code != 200:
            log.warning("assigning %s failed: %s", labels, answer.text[:200])
            continue
        objects[answer.json()["object"]["name"].lower()] = int(answer.json()["object"]["id"])
        assigned += len(labels)
    return {"labels": assigned, "objects": len(components)}


def run_job(researcher: httpx.Client, path: str, body: dict[str, Any], poll: str, timeout: float,
            on_progress: Callable[[float, str], None] | None = None) -> dict[str, Any]:
    """POST a job, poll it until it finishes; the finished JobOut (RuntimeError naming the job if it failed)."""
    job = researcher.post(path, json=body).raise_for_status().json()
    deadline = time.monotonic() + timeout
    while job["status"] not in ("succeeded", "failed"):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path}: job {job['id']} still {job['status']} after {timeout:.0f} s")
        time.sleep(1.0)
        job = researcher.get(poll.format(id=job["id"])).raise_for_status().json()
        if on_progress:
            on_progress(float(job["progress"]), str(job.get("message") or ""))
    if job["status"] == "failed":
        raise RuntimeError(f"{path}: job {job['id']} failed: {job.get('error')}")
    return dict(job)


def study_report(researcher: httpx.Client, study_id: int) -> dict[str, Any]:
    """``GET /studies/{id}/report``."""
    return dict(researcher.get(f"/studies/{study_id}/report").raise_for_status().json())


# --- the whole run ----------------------------------------------------------------------------------

@dataclass
class Progress:
    """Callbacks of a run, for the command line's progress bar (all optional)."""

    sessions: Callable[[int, int, int], None] = lambda done, total, grasps: None
    stage: Callable[[str], None] = lambda text: None


def sign_up_bots(url: str, the_plan: SimulationPlan, stop: threading.Event) -> list[BotParticipant]:
    """Start every bot; they sign up and wait to be told their study (``assign_bots``)."""
    tag = secrets.token_hex(3)
    bots = [BotParticipant(url, number + 1, the_plan.seed * 1000 + number, stop, tag)
            for number in range(the_plan.participants)]
    for bot in bots:
        bot.start()
    deadline = time.monotonic() + 60 + 3 * the_plan.participants
    for bot in bots:
        bot.registered.wait(max(0.0, deadline - time.monotonic()))
    return bots


def assign_bots(bots: list[BotParticipant], study_id: int, slots: list[dict[str, Any]], the_plan: SimulationPlan) -> None:
    """Tell each bot its study; the bookers (a seeded choice) take the earliest slots, the others queue."""
    choices = random.Random(the_plan.seed)
    order = list(range(len(bots)))
    choices.shuffle(order)
    bookers = set(order[:the_plan.bookers])
    booked = iter(slots)
    for number, bot in enumerate(bots):
        bot.study_id = study_id
        bot.slot = next(booked, None) if number in bookers else None
        bot.go.set()


def run_bots(bots: list[BotParticipant], the_plan: SimulationPlan, progress: Progress,
             stop: threading.Event) -> list[BotParticipant]:
    """Wait until every bot is done or the time is up (then ask the rest to end their sessions)."""
    deadline = time.monotonic() + FIRST_SLOT_DELAY_S + 60 * the_plan.minutes
    while True:
        done = sum(b.tally.done for b in bots)
        progress.sessions(done, len(bots), sum(b.tally.captured for b in bots))
        if done == len(bots):
            break
        if time.monotonic() > deadline and not stop.is_set():
            log.info("the study's %d minutes are up: the remaining participants end their sessions", the_plan.minutes)
            stop.set()
        if time.monotonic() > deadline + 120:
            log.warning("%d participant(s) did not finish 2 minutes after the end", len(bots) - done)
            break
        time.sleep(1.0)
    return bots


def close_the_loop(researcher: httpx.Client, study_id: int, captured: int, seed: int, progress: Progress,
                   build_timeout: float = 1800) -> dict[str, Any]:
    """Wait for the records, curate, build models, evaluate; returns what each step did."""
    progress.stage("waiting for the last grasp records")
    records = wait_for_records(researcher, study_id, captured)
    steps: dict[str, Any] = {"records": records}
    if records == 0:
        return steps
    progress.stage("curating the labels with the dashboard's suggestions")
    steps["curation"] = curate(researcher, study_id)
    progress.stage("building models")
    build = run_job(researcher, "/model-builds", {"study_id": study_id, "mode": "full"}, "/jobs/{id}", build_timeout,
                    lambda p, m: progress.stage(f"building models: {100 * p:.0f}% {m}"))
    steps["model_build_job"] = build["id"]
    progress.stage("evaluating recognition")
    try:
        evaluation = run_job(researcher, "/evaluations", {"study_id": study_id, "iterations": 3, "seed": seed},
                             "/evaluations/{id}", build_timeout, lambda p, m: progress.stage(f"evaluating: {100 * p:.0f}%"))
        steps["evaluation_job"] = evaluation["id"]
    except (RuntimeError, httpx.HTTPStatusError) as exc:  # e.g. too few views per object to split
        log.warning("evaluation: %s", exc)
        steps["evaluation_error"] = str(exc)
    return steps


def simulate(url: str, email: str, password: str, the_plan: SimulationPlan, progress: Progress | None = None,
             stop: threading.Event | None = None) -> dict[str, Any]:
    """Run the study on a platform at ``url`` as researcher ``email``; returns the report with a
    ``simulation`` section (the plan, what each bot did, the loop's steps)."""
    progress = progress or Progress()
    stop = stop or threading.Event()
    wait_for(lambda: _answers(f"{url}/api/v1/health"), 120, f"the platform at {url}")
    researcher = api_client(url, email, password)
    robots = sim_robots(researcher, the_plan.robots)
    wanted = {r["id"] for r in robots}
    wait_for(lambda: wanted <= {h["robot_id"] for h in researcher.get("/robots/health").json() if h["reachable"]},
             120, f"the bridges of robots {sorted(wanted)}", every=2.0)
    progress.stage(f"signing up {the_plan.participants} participants")
    bots = sign_up_bots(url, the_plan, stop)
    study_id, slots = create_study(researcher, the_plan, robots)
    log.info("study %d: %d participants, %d-minute sessions, %d slots on %d robot(s)", study_id, the_plan.participants,
             the_plan.session_minutes, len(slots), len(robots))
    assign_bots(bots, study_id, slots, the_plan)
    run_bots(bots, the_plan, progress, stop)
    tallies = [b.tally for b in bots]
    steps = close_the_loop(researcher, study_id, sum(t.captured for t in tallies), the_plan.seed, progress)
    progress.stage("fetching the study report")
    report = study_report(researcher, study_id)
    report["simulation"] = {
        "plan": the_plan.__dict__, "robots": [r["id"] for r in robots], "steps": steps,
        "bots": [_tally_row(b.email, t) for b, t in zip(bots, tallies)],
    }
    return report


def _answers(url: str) -> bool:
    try:
        return httpx.get(url, timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def _tally_row(email: str, tally: Tally) -> dict[str, Any]:
    return {"email": email, "route": tally.route, "session_id": tally.session_id, "attempts": tally.attempts,
            "captured": tally.captured, "placements": tally.placements, "placement_hits": tally.placement_hits,
            "labels": tally.labels, "error": tally.error}
