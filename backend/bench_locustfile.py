"""Locust users for the load benchmark (``python -m backend.bench_load`` runs them; see docs/reliability.md).

Participants, each logged in as its own registered account (tokens from ``BENCH_TOKENS``), browse
(``GET /studies``, ``GET /users/me``, ``GET /studies/{id}``) and, one request in ten, recognise a
real Kinect view (``POST /recognitions``). A few queue watchers join the study's live queue and hold
its server-sent event stream open. ``BENCH_SHAPE`` ``paced``: each participant one request a second, at a phase of its own;
``closed``: the next request as soon as the last is answered; ``recognise``: ``Recogniser`` users only,
each recognising as soon as its last recognition is answered. A paced participant's recognition
runs beside its browsing (it does not hold back the next request); a closed-loop one waits for it.

Every request's outcome goes to ``BENCH_OUT`` (JSON) at the end, counted from the moment every user
has started, so the driver computes percentiles over exactly the measured window.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import random
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gevent  # type: ignore[import-untyped]  # no stubs; locust runs on it
from locust import FastHttpUser, HttpUser, User, constant, events, task

SHAPE = os.environ.get("BENCH_SHAPE", "paced")
TOKENS: list[str] = json.loads(Path(os.environ["BENCH_TOKENS"]).read_text()) if "BENCH_TOKENS" in os.environ else []
WATCHER_TOKENS: list[str] = (json.loads(Path(os.environ["BENCH_WATCHER_TOKENS"]).read_text())
                             if "BENCH_WATCHER_TOKENS" in os.environ else [])
STUDY_ID = int(os.environ.get("BENCH_STUDY_ID", "1"))
CLOUDS = sorted(Path(os.environ.get("BENCH_CLOUDS", "/nonexistent")).glob("*.pcd"))
STREAM_HOLD_S = float(os.environ.get("BENCH_STREAM_HOLD_S", "10"))
API = "/api/v1"
READS = ("GET /studies", "GET /users/me", "GET /studies/{id}")
PACE_S = 1.0  # a paced participant's time between requests

_participants = itertools.count()
_watchers = itertools.count()
_window: dict[str, float] = {"begun": 0.0, "start": 0.0, "stop": 0.0}
_records: list[tuple[str, float, str, float]] = []  # (name, ms, outcome: "ok" | "refused" | an error, s since start)
_stream_events = [0]


def _multipart(path: Path) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"cloud\"; filename=\"{path.name}\"\r\n"
            f"Content-Type: application/octet-stream\r\n\r\n").encode() + path.read_bytes() + f"\r\n--{boundary}--\r\n".encode()
    return body, f"multipart/form-data; boundary={boundary}"


_BODIES = [_multipart(p) for p in CLOUDS]


@events.test_start.add_listener
def _begun(**_: Any) -> None:
    _window["begun"] = time.monotonic()


@events.spawning_complete.add_listener
def _measure_from_now(user_count: int, **_: Any) -> None:
    _records.clear()
    _window["start"] = time.monotonic()


@events.request.add_listener
def _record(request_type: str, name: str, response_time: float, response_length: int, response: Any = None,
            exception: BaseException | None = None, context: dict[str, Any] | None = None, **_: Any) -> None:
    if not _window["start"]:
        return
    status = getattr(response, "status_code", None)
    if exception is None:
        outcome = "ok"
    elif status == 503 and (getattr(response, "headers", None) or {}).get("retry-after"):
        outcome = "refused"
    else:
        outcome = f"{status or type(exception).__name__}: {str(exception)[:120]}"
    _records.append((name, response_time, outcome, time.monotonic() - _window["start"]))


@events.test_stop.add_listener
def _dump(**_: Any) -> None:
    _window["stop"] = time.monotonic()
    out = os.environ.get("BENCH_OUT")
    if out:
        Path(out).write_text(json.dumps({"window_s": _window["stop"] - _window["start"],
                                         "spawn_s": _window["start"] - _window["begun"], "records": _records,
                                         "stream_events": _stream_events[0]}))


def independent_pacing(period_s: float) -> Callable[[User], float]:
    """One request every ``period_s`` on a schedule of the user's own, from a random phase: people act
    independently of each other. (Locust's ``constant_throughput`` keeps a user's phase only while each
    request takes less than the period: after one stall, such as the cold start, every late user's wait
    ends at the same moment and from then on they all ask in the same instant each second, a burst of
    every client at once that no crowd makes.) A turn missed because the last answer came late is
    skipped, not caught up on, so a slow server shows as fewer reads per second."""

    def wait(user: User) -> float:
        now = time.monotonic()
        due = getattr(user, "_paced_next", None)  # set by a user that started at its own phase
        due = now + random.random() * period_s if due is None else due + period_s
        if due < now:
            due += math.ceil((now - due) / period_s) * period_s
        user._paced_next = due  # type: ignore[attr-defined]
        return due - now

    return wait


class Participant(FastHttpUser):
    """One registered participant browsing and, now and then, recognising an object."""

    wait_time = independent_pacing(PACE_S) if SHAPE == "paced" else constant(0)
    network_timeout = 30.0
    connection_timeout = 30.0

    def on_start(self) -> None:
        self.headers = {"Authorization": f"Bearer {TOKENS[next(_participants) % len(TOKENS)]}"}
        if SHAPE == "paced":
            # the first request at the participant's own phase too: Locust starts every user at once,
            # and their first requests would otherwise all arrive in the same few milliseconds
            phase = random.random() * PACE_S
            self._paced_next = time.monotonic() + phase
            gevent.sleep(phase)

    def _read(self, path: str, name: str) -> None:
        with self.client.get(f"{API}{path}", headers=self.headers, name=name, catch_response=True) as response:
            if response.status_code != 200:
                response.failure(f"{response.status_code} {response.text[:100] if response.text else ''}")

    @task(3)
    def studies(self) -> None:
        self._read("/studies", READS[0])

    @task(3)
    def me(self) -> None:
        self._read("/users/me", READS[1])

    @task(3)
    def study(self) -> None:
        self._read(f"/studies/{STUDY_ID}", READS[2])

    @task(1)
    def recognise(self) -> None:
        if SHAPE == "paced":
            # a paced participant keeps to one request a second while a recognition is answered
            gevent.spawn(self._recognise)
        else:
            self._recognise()

    def _recognise(self) -> None:
        body, content_type = random.choice(_BODIES)
        # geventhttpclient sends bytes as they are; FastHttpSession's annotation lists only str
        with self.client.post(f"{API}/recognitions", data=body, name="POST /recognitions", catch_response=True,  # type: ignore[arg-type]
                              headers={**self.headers, "Content-Type": content_type}) as response:
            if response.status_code != 200:
                # 503 + Retry-After is the in-flight limit refusing at once; recorded as "refused"
                response.failure(f"{response.status_code} {response.text[:100] if response.text else ''}")


class Recogniser(FastHttpUser):
    """Only recognitions, each as soon as the last is answered: the recognition shape, which measures
    what the recognition workers deliver against their own time per recognition."""

    wait_time = constant(0)
    network_timeout = 60.0
    connection_timeout = 30.0

    def on_start(self) -> None:
        self.headers = {"Authorization": f"Bearer {TOKENS[next(_participants) % len(TOKENS)]}"}

    @task
    def recognise(self) -> None:
        Participant._recognise(self)  # type: ignore[arg-type]  # the same request as a participant's


class QueueWatcher(HttpUser):
    """A participant in the live queue holding its server-sent event stream open, reconnecting after
    ``BENCH_STREAM_HOLD_S`` (or when the stream ends: the offer expired, the study ended)."""

    fixed_count = int(os.environ.get("BENCH_WATCHERS", "5"))
    wait_time = constant(0.5)

    def on_start(self) -> None:
        self.headers = {"Authorization": f"Bearer {WATCHER_TOKENS[next(_watchers) % max(len(WATCHER_TOKENS), 1)]}"}

    @task
    def watch(self) -> None:
        joined = self.client.post(f"{API}/studies/{STUDY_ID}/join", headers=self.headers, name="POST /studies/{id}/join")
        if joined.status_code != 200:
            return
        until = time.monotonic() + STREAM_HOLD_S
        with self.client.get(f"{API}/studies/{STUDY_ID}/queue/events", headers=self.headers, stream=True,
                             name="SSE /studies/{id}/queue/events", timeout=30, catch_response=True) as response:
            if response.status_code != 200:
                response.failure(f"{response.status_code}")
                return
            for line in response.iter_lines():
                if line.startswith(b"event: queue"):
                    _stream_events[0] += 1
                if time.monotonic() > until:
                    break
        self.client.delete(f"{API}/studies/{STUDY_ID}/queue/me", headers=self.headers, name="DELETE /studies/{id}/queue/me")
