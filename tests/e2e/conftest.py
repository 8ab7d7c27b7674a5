"""End-to-end fixtures: the real ``crowdgrasp serve`` in a subprocess, and Debian's Chromium via Playwright."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.conftest import stop_process

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-quic"]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class LiveServer:
    url: str
    data_dir: Path
    process: subprocess.Popen[bytes]

    def researcher_login(self) -> tuple[str, str]:
        email, password = (self.data_dir / "researcher-login.txt").read_text().split()
        return email, password


@pytest.fixture(scope="module")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data_dir = tmp_path_factory.mktemp("serve")
    port = free_port()
    log = open(data_dir / "serve.log", "wb")
    process = subprocess.Popen(
        [sys.executable, "-m", "crowdgrasp.cli", "serve", "--port", str(port), "--data-dir", str(data_dir),
         "--no-bridge", "--no-worker"], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
        env={**os.environ, "CROWDGRASP_SESSION_REAPER_INTERVAL_SECONDS": "0.5"})
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 60
    while time.time() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"crowdgrasp serve exited: {(data_dir / 'serve.log').read_text()[-3000:]}")
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.3)
    else:
        process.kill()
        raise RuntimeError("crowdgrasp serve did not come up within 60 s")
    try:
        yield LiveServer(url, data_dir, process)
    finally:
        stop_process(process)
        log.close()


def _launch(args: list[str]) -> Iterator[object]:
    """Debian's Chromium under Playwright, with these flags."""
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: `make test` installs Debian's chromium package")
    with sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=CHROMIUM, args=args, headless=True)
        yield instance
        instance.close()


def _page(browser, width: int, height: int, bypass_csp: bool = True):  # noqa: ANN001, ANN202
    # Playwright's wait_for_function compiles its predicate with eval, which the app's
    # Content-Security-Policy (no 'unsafe-eval') refuses; tests/e2e/test_csp.py runs under the policy.
    context = browser.new_context(viewport={"width": width, "height": height}, bypass_csp=bypass_csp)
    page = context.new_page()
    page.set_default_timeout(15_000)
    yield page
    context.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    yield from _launch(CHROMIUM_ARGS)


@pytest.fixture
def page(browser):  # noqa: ANN001, ANN201
    yield from _page(browser, 1200, 800)


def screenshot(page, name: str) -> Path:  # noqa: ANN001
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


# --- the platform with a simulated robot the tests can restart (teleoperation tests) ---------------

GL_ARGS = [*CHROMIUM_ARGS, "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # WebGL without a GPU
ADMIN_EMAIL, ADMIN_PASSWORD = "admin@e2e.test", "an-admin-password"


def _wait_for(check, timeout: float, what: str) -> None:  # noqa: ANN001
    deadline = time.time() + timeout
    while time.time() < deadline:
        if check():
            return
        time.sleep(0.3)
    raise RuntimeError(f"{what} within {timeout:.0f} s")


@dataclass
class RobotPlatform:
    """``crowdgrasp serve`` without its own bridge, plus a ``crowdgrasp bridge --sim`` the tests own."""

    url: str
    data_dir: Path
    bridge_port: int
    robot_id: int
    robot_token: str
    robot_secret: str
    bridge: subprocess.Popen[bytes] | None = None

    def _logged_in(self, email: str, password: str) -> httpx.Client:
        login = httpx.post(f"{self.url}/api/v1/auth/login", json={"email": email, "password": password}, timeout=10)
        token = login.raise_for_status().json()["access_token"]
        return httpx.Client(base_url=f"{self.url}/api/v1", timeout=10, headers={"Authorization": f"Bearer {token}"})

    def researcher(self) -> httpx.Client:
        email, password = (self.data_dir / "researcher-login.txt").read_text().split()
        return self._logged_in(email, password)

    def admin(self) -> httpx.Client:
        return self._logged_in(ADMIN_EMAIL, ADMIN_PASSWORD)

    def end_live_sessions(self) -> list[int]:
        """End every live session (an admin's `status=live` view covers all studies); the ended ids."""
        with self.admin() as admin:
            live = admin.get("/sessions", params={"status": "live"}).raise_for_status().json()
            for session in live:
                admin.post(f"/sessions/{session['id']}/end", json={"reason": "test teardown"}).raise_for_status()
        return [session["id"] for session in live]

    def start_bridge(self) -> None:
        log = open(self.data_dir / "bridge.log", "ab")
        self.bridge = subprocess.Popen(
            [sys.executable, "-m", "crowdgrasp.cli", "bridge", "--robot-id", str(self.robot_id), "--sim", "--host", "127.0.0.1",
             "--port", str(self.bridge_port), "--backend-url", self.url, "--spool-dir", str(self.data_dir / "bridge-spool"),
             "--seed", "5"],
            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
            env={**os.environ, "CROWDGRASP_ROBOT_TOKEN": self.robot_token, "CROWDGRASP_ROBOT_SECRET": self.robot_secret})

        def ready() -> bool:
            if self.bridge is not None and self.bridge.poll() is not None:
                raise RuntimeError(f"bridge exited: {(self.data_dir / 'bridge.log').read_text()[-3000:]}")
            try:
                with socket.create_connection(("127.0.0.1", self.bridge_port), timeout=0.5):
                    return True
            except OSError:
                return False

        _wait_for(ready, 90, "the simulated robot did not come up")

    def stop_bridge(self) -> None:
        if self.bridge is None:
            return
        stop_process(self.bridge, timeout=20)
        self.bridge = None


@contextlib.contextmanager
def running_robot_platform(data_dir: Path) -> Iterator[RobotPlatform]:
    """Serve the platform from ``data_dir`` with a simulated robot the caller can stop and start."""
    port, bridge_port = free_port(), free_port()
    log = open(data_dir / "serve.log", "wb")
    env = {**os.environ, "CROWDGRASP_SESSION_REAPER_INTERVAL_SECONDS": "0.5"}
    server = subprocess.Popen(
        [sys.executable, "-m", "crowdgrasp.cli", "serve", "--port", str(port), "--data-dir", str(data_dir),
         "--bridge-port", str(bridge_port), "--no-bridge", "--no-worker"], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}"
    platform: RobotPlatform | None = None
    try:
        def healthy() -> bool:
            if server.poll() is not None:
                raise RuntimeError(f"crowdgrasp serve exited: {(data_dir / 'serve.log').read_text()[-3000:]}")
            try:
                return httpx.get(f"{url}/api/v1/health", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        _wait_for(healthy, 60, "crowdgrasp serve did not come up")
        # an admin issues the robot's credentials, so this process can run (and restart) the bridge itself
        subprocess.run([sys.executable, "-m", "crowdgrasp.cli", "users", "create", "--email", ADMIN_EMAIL, "--password",
                        ADMIN_PASSWORD, "--role", "admin", "--data-dir", str(data_dir)], check=True, cwd=ROOT, env=env,
                       capture_output=True)
        with httpx.Client(base_url=f"{url}/api/v1", timeout=10) as admin:
            admin.post("/auth/login", json={"email": ADMIN_EMAIL, "password": ADMIN_PASSWORD}).raise_for_status()
            robot = next(r for r in admin.get("/robots").raise_for_status().json() if r["kind"] == "sim")
            credentials = admin.post(f"/robots/{robot['id']}/credentials").raise_for_status().json()
        platform = RobotPlatform(url, data_dir, bridge_port, robot["id"], credentials["token"], credentials["secret"])
        platform.start_bridge()
        yield platform
    finally:
        if platform is not None:
            platform.stop_bridge()
        stop_process(server)
        log.close()


@pytest.fixture(scope="module")
def robot_platform(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RobotPlatform]:
    with running_robot_platform(tmp_path_factory.mktemp("robot-platform")) as platform:
        yield platform


@pytest.fixture(scope="module")
def gl_browser() -> Iterator[object]:
    """Chromium with software WebGL (SwiftShader), for the teleoperation page's 3D view."""
    yield from _launch(GL_ARGS)


@pytest.fixture
def gl_page(gl_browser):  # noqa: ANN001, ANN201
    yield from _page(gl_browser, 1280, 860)
