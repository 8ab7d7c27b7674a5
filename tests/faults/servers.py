"""Private Redis and PostgreSQL servers that a fault test may kill and restart (never the machine's
shared ones, which other tests are using)."""

from __future__ import annotations

import glob
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import psycopg
import redis

from tests.e2e.conftest import free_port


def _wait(check: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise RuntimeError(f"{what} within {timeout_s:.0f} s")


class PrivateRedis:
    """``redis-server`` on a free port, with an append-only file fsynced on every write (what
    production must configure for queued jobs to survive a restart)."""

    def __init__(self, directory: Path) -> None:
        self.directory, self.port = directory, free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.process: subprocess.Popen[bytes] | None = None
        directory.mkdir(parents=True, exist_ok=True)

    def start(self) -> None:
        if shutil.which("redis-server") is None:
            raise RuntimeError("redis-server is not installed (Debian's redis-server package; `make services` uses it too)")
        self.process = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "yes",
             "--appendfsync", "always", "--dir", str(self.directory)],
            stdout=(self.directory / "redis.log").open("ab"), stderr=subprocess.STDOUT)
        _wait(self._answers, 10, f"redis-server did not answer on port {self.port}")

    def _answers(self) -> bool:
        try:
            return bool(self.client().ping())
        except redis.RedisError:
            return False

    def client(self) -> redis.Redis:
        return redis.Redis.from_url(self.url, socket_timeout=2)

    def kill(self) -> None:
        """The process dies at once (no shutdown save): only what the append-only file holds survives."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait()

    def restart(self) -> None:
        self.kill()
        self.start()


class PrivatePostgres:
    """A throw-away PostgreSQL cluster (``initdb``) on a free port, stopped and started as the test
    needs. PostgreSQL refuses to run as root: as root, the cluster runs as the ``postgres`` user."""

    def __init__(self) -> None:
        found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
        if not found:
            raise RuntimeError("no PostgreSQL server binaries under /usr/lib/postgresql/*/bin")
        self.bin = Path(found[-1]).parent
        # a folder of its own under /tmp: pytest's tmp_path is private to the user running the tests
        self.directory, self.port = Path(tempfile.mkdtemp(prefix="crowdgrasp-pg-")), free_port()
        self.data = self.directory / "data"
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"
        self.process: subprocess.Popen[bytes] | None = None
        self._as_user: list[str] = []
        if os.geteuid() == 0:
            if shutil.which("runuser") is None:
                raise RuntimeError("running as root without runuser: cannot start a PostgreSQL cluster")
            self._as_user = ["runuser", "-u", "postgres", "--"]
            shutil.chown(self.directory, "postgres", "postgres")
        made = subprocess.run([*self._as_user, str(self.bin / "initdb"), "-D", str(self.data), "-U", "postgres",
                               "--auth=trust", "--no-sync", "-E", "UTF8"], capture_output=True, text=True)
        if made.returncode != 0:
            self.remove()
            raise RuntimeError(f"initdb failed: {made.stderr.strip()[-500:]}")

    def start(self) -> None:
        self.process = subprocess.Popen(
            [*self._as_user, str(self.bin / "postgres"), "-D", str(self.data), "-p", str(self.port),
             "-k", str(self.directory), "-c", "listen_addresses=127.0.0.1", "-c", "fsync=off"],
            stdout=(self.directory / "postgres.log").open("ab"), stderr=subprocess.STDOUT)
        _wait(self._answers, 30, f"PostgreSQL did not accept connections on port {self.port}")

    def _answers(self) -> bool:
        try:
            with psycopg.connect(f"postgresql://postgres@127.0.0.1:{self.port}/postgres", connect_timeout=1):
                return True
        except psycopg.OperationalError:
            return False

    def stop(self) -> None:
        """A fast shutdown, as ``systemctl restart postgresql`` does: open connections are cut."""
        if self.process is not None and self.process.poll() is None:
            # the postmaster itself (runuser does not pass signals on); its pid heads postmaster.pid
            postmaster = int((self.data / "postmaster.pid").read_text().split()[0])
            os.kill(postmaster, signal.SIGINT)
            self.process.wait(timeout=30)

    def remove(self) -> None:
        self.stop()
        shutil.rmtree(self.directory, ignore_errors=True)
