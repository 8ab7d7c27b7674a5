"""Shared test set-up: the project root on sys.path and the real services' addresses."""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest

# Passwords are hashed at a test's cost (argon2id's least memory), in this process and in every server
# a test starts: at the real cost each registration and login took 0.16 s of CPU, minutes of the suite.
os.environ.setdefault("CROWDGRASP_PASSWORD_HASH_TIME_COST", "1")
os.environ.setdefault("CROWDGRASP_PASSWORD_HASH_MEMORY_KIB", "64")

from backend.core.config import get_settings  # noqa: E402 - the settings read the environment above
from crowdgrasp.shared_data import shared_dir

POSTGRES_URL = os.environ.get("CROWDGRASP_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("CROWDGRASP_TEST_REDIS_URL", "redis://127.0.0.1:6379/15")

# Real sensor clouds and scanned objects (see their SOURCES.md).
SHARED = shared_dir()
REALDATA = SHARED / "realdata"


@pytest.fixture
def data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A fresh CROWDGRASP_DATA_DIR for commands that read the process-wide settings (the CLI)."""
    monkeypatch.setenv("CROWDGRASP_DATA_DIR", str(tmp_path / "var"))
    get_settings.cache_clear()
    yield tmp_path / "var"
    get_settings.cache_clear()


def stop_process(process: subprocess.Popen, timeout: float = 15,  # type: ignore[type-arg]
                 signum: int = signal.SIGTERM) -> bool:
    """``signum`` (SIGTERM), then SIGKILL once ``timeout`` seconds pass without an exit (a hung child never
    hangs the run); True when the process exited of itself."""
    process.send_signal(signum)
    try:
        process.wait(timeout=timeout)
        return True
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=10)
        return False


def kill_leftovers(children: list[psutil.Process]) -> None:
    """Kill whatever of ``children`` still runs (after a failed test: nothing may outlive it)."""
    for child in children:
        try:
            child.kill()
        except psutil.NoSuchProcess:
            pass
