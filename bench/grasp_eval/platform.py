"""The platform grasp-eval is a client of: started here (``crowdgrasp serve --no-bridge`` on the run's
data folder) or one that runs (``--api URL``), driven over REST only.

What goes through the API: the model build (``POST /model-builds``, ``GET /jobs/{id}``), every
recognition (``POST /api/v1/recognitions``, a staff login), every outcome
(``POST /models/{id}/grasp-outcomes``, the robot's token) and the raw-record baseline's pose
(``GET /grasps/{id}``). The crowd's records go in as ``crowdgrasp dataset import`` puts them, on the
started platform's data folder (the API has no dataset upload).
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from robot_bridge.pcd import write_pcd
from worker.perception.grasps import pose_matrix

log = logging.getLogger(__name__)

RECOGNITIONS = "POST /api/v1/recognitions"
ADMIN_EMAIL = "grasp-eval@example.org"
STARTUP_TIMEOUT_S = 120.0
BUILD_TIMEOUT_S = 3600.0
ROBOT_NAME = "grasp-eval-pr2"


class PlatformError(RuntimeError):
    """The platform refused or failed a request (the message says which and why)."""


@dataclass
class Recognition:
    """What ``POST /recognitions`` answered, and how long the round trip took."""

    answer: dict[str, Any]
    round_trip_ms: float

    @property
    def label(self) -> str:
        return str(self.answer.get("label") or "unknown")

    @property
    def model_id(self) -> int | None:
        value = self.answer.get("model_id")
        return int(value) if value is not None else None

    @property
    def grasps(self) -> list[dict[str, Any]]:
        return list(self.answer.get("grasps") or [])


class Platform:
    """A running CrowdGrasp, over HTTP: a staff bearer token and a robot token."""

    def __init__(self, url: str, staff_token: str, robot_token: str, data_dir: Path | None = None) -> None:
        self.url = url.rstrip("/")
        self.data_dir = data_dir  # only for a platform started here: where the crowd's records are imported
        self.http = httpx.Client(base_url=f"{self.url}/api/v1", timeout=120.0)
        self.staff = {"Authorization": f"Bearer {staff_token}"}
        self.robot = {"Authorization": f"Bearer {robot_token}"}

    def close(self) -> None:
        self.http.close()

    def _checked(self, response: httpx.Response, what: str) -> Any:
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail")
            except ValueError:
                detail = response.text[:300]
            raise PlatformError(f"{what}: {response.status_code} {detail}")
        return response.json()

    # -- records and models -------------------------------------------------------------------
    def import_records(self, dataset_dir: Path) -> None:
        """The crowd's records into the started platform's database (``crowdgrasp dataset import``)."""
        if self.data_dir is None:
            raise PlatformError("the crowd's records can only be imported into a platform grasp-eval started "
                                "(the API has no dataset upload): run without --api, or build the models there first")
        done = subprocess.run([sys.executable, "-m", "crowdgrasp.cli", "dataset", "import", str(dataset_dir),
                               "--data-dir", str(self.data_dir)], capture_output=True, text=True)
        if done.returncode != 0:
            raise PlatformError(f"the crowd's records did not import: {done.stderr.strip()[-500:]}")
        log.info("%s", done.stdout.strip())

    def build(self) -> dict[str, Any]:
        """A full build of the global models through the API; the job's result once it succeeded."""
        job = self._checked(self.http.post("/model-builds", headers=self.staff, json={"study_id": None, "mode": "full"}),
                            "POST /model-builds")
        deadline = time.monotonic() + BUILD_TIMEOUT_S
        while time.monotonic() < deadline:
            job = self._checked(self.http.get(f"/jobs/{job['id']}", headers=self.staff), "GET /jobs")
            if job["status"] == "succeeded":
                return dict(job.get("result") or {})
            if job["status"] == "failed":
                raise PlatformError(f"the model build failed: {job.get('message')}")
            time.sleep(1.0)
        raise PlatformError(f"the model build did not finish within {BUILD_TIMEOUT_S:.0f} s")

    def models(self) -> list[dict[str, Any]]:
        return list(self._checked(self.http.get("/models", headers=self.staff), "GET /models"))

    # -- what a robot does ---------------------------------------------------------------------
    def recognise(self, points: np.ndarray, colours: np.ndarray, support_plane: float | None = None,
                  plan: bool = True) -> Recognition:
        """``POST /api/v1/recognitions`` with a segmented cloud (PCD, the robot's base frame)."""
        data: dict[str, str] = {"plan": "true" if plan else "false"}
        if support_plane is not None:
            data["support_plane"] = f"{support_plane:.6f}"
        t0 = time.perf_counter()
        response = self.http.post("/recognitions", headers=self.staff, data=data,
                                  files={"cloud": ("segment.pcd", write_pcd(points, colours))})
        answer = self._checked(response, RECOGNITIONS)
        return Recognition(answer, 1000 * (time.perf_counter() - t0))

    def record_outcome(self, model_id: int, grasp_id: str, success: bool) -> None:
        """An executed grasp's outcome, reported by the robot with its token."""
        self._checked(self.http.post(f"/models/{model_id}/grasp-outcomes", headers=self.robot,
                                     json={"grasp_id": grasp_id, "success": success}), "POST /models/{id}/grasp-outcomes")

    def record_pose(self, grasp_id: str) -> np.ndarray | None:
        """The gripper pose a grasp record holds, in its own base_link (the raw-record baseline)."""
        if not grasp_id.isdigit():
            return None
        record = self._checked(self.http.get(f"/grasps/{grasp_id}", headers=self.staff), "GET /grasps/{id}")
        pose = record.get("gripper_pose") or {}
        if "position" not in pose or "orientation" not in pose:
            return None
        return pose_matrix(pose["position"], pose["orientation"])


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "crowdgrasp.cli", *args]


def _wait_until_up(url: str, server: subprocess.Popen[bytes], log_path: Path) -> None:
    """Until ``GET /health?workers=true`` says the worker answers (or the server died)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise PlatformError(f"crowdgrasp serve exited ({server.returncode}): {log_path.read_text()[-1500:]}")
        try:
            if httpx.get(f"{url}/api/v1/health", params={"workers": "true"}, timeout=5).json().get("workers") == "ok":
                return
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.5)
    raise PlatformError(f"the platform at {url} did not come up with a worker within {STARTUP_TIMEOUT_S:.0f} s")


def _login(url: str, email: str, password: str) -> str:
    response = httpx.post(f"{url}/api/v1/auth/login", json={"email": email, "password": password}, timeout=30)
    if response.status_code != 200:
        raise PlatformError(f"login as {email} at {url}: {response.status_code} {response.text[:200]}")
    return str(response.json()["access_token"])


def _robot_token(url: str, staff_token: str) -> str:
    """A robot registered for the run (admin): its token reports the outcomes."""
    response = httpx.post(f"{url}/api/v1/robots", headers={"Authorization": f"Bearer {staff_token}"}, timeout=30,
                          json={"name": f"{ROBOT_NAME}-{secrets.token_hex(3)}", "kind": "sim",
                                "bridge_url": "ws://127.0.0.1:9", "description": "grasp-eval's simulated PR2"})
    if response.status_code != 201:
        raise PlatformError(f"registering grasp-eval's robot: {response.status_code} {response.text[:200]}")
    return str(response.json()["token"])


@contextmanager
def started_platform(data_dir: Path) -> Iterator[Platform]:
    """``crowdgrasp serve --no-bridge`` on ``data_dir`` (its embedded database, broker and worker), with
    an admin login and a robot made for the run; stopped when the block ends."""
    data_dir.mkdir(parents=True, exist_ok=True)
    password = secrets.token_urlsafe(12)
    login_file = data_dir / "grasp-eval-login.txt"
    if login_file.is_file():  # a kept run: its admin already exists
        password = login_file.read_text().split("\n")[1]
    else:
        subprocess.run(_cli("users", "create", "--email", ADMIN_EMAIL, "--password", password, "--role", "admin",
                            "--data-dir", str(data_dir)), check=True, capture_output=True)
        login_file.write_text(f"{ADMIN_EMAIL}\n{password}\n")
        login_file.chmod(0o600)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = data_dir / "serve.log"
    with log_path.open("ab") as serve_log:
        server = subprocess.Popen(_cli("serve", "--no-bridge", "--data-dir", str(data_dir), "--port", str(port)),
                                  stdout=serve_log, stderr=subprocess.STDOUT, start_new_session=True,
                                  env={**os.environ, "CROWDGRASP_DATA_DIR": str(data_dir)})
    platform: Platform | None = None
    try:
        _wait_until_up(url, server, log_path)
        staff = _login(url, ADMIN_EMAIL, password)
        platform = Platform(url, staff, _robot_token(url, staff), data_dir)
        log.info("platform up at %s (data in %s)", url, data_dir)
        yield platform
    finally:
        if platform is not None:
            platform.close()
        server.terminate()  # serve stops its worker on SIGTERM
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


@contextmanager
def running_platform(url: str, robot_token: str, email: str, password: str) -> Iterator[Platform]:
    """A platform that runs already: a staff login (recognitions, the build) and the robot's token."""
    platform = Platform(url, _login(url.rstrip("/"), email, password), robot_token)
    try:
        yield platform
    finally:
        platform.close()
