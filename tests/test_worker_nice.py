"""``crowdgrasp worker --nice N`` lowers the priority of the worker's whole scheduler autogroup when it
leads its own session (as ``crowdgrasp serve`` starts it), and never that of a shell's session."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

AUTOGROUP = Path("/proc/self/autogroup")
pytestmark = pytest.mark.skipif(not AUTOGROUP.exists(), reason="this kernel has no autogroup scheduling")

PROBE = ("import sys; from pathlib import Path; from backend.cli import _nice_own_autogroup; "
         "print(_nice_own_autogroup(7), Path('/proc/self/autogroup').read_text().split()[-1])")


def _probe(new_session: bool) -> tuple[str, str]:
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60,
                          start_new_session=new_session, check=True)
    was_set, niceness = done.stdout.split()
    return was_set, niceness


def test_a_session_leading_worker_nices_its_autogroup() -> None:
    assert _probe(new_session=True) == ("True", "7")


def test_a_worker_in_someone_elses_session_leaves_the_group_alone() -> None:
    shown = AUTOGROUP.read_text().split()
    if not shown:  # the kernel shows nothing for its own first group (a container's init session, as CI's)
        pytest.skip("this test's session is in the kernel's default group, which has no niceness of its own")
    before = shown[-1]
    assert _probe(new_session=False) == ("False", before)
    assert AUTOGROUP.read_text().split()[-1] == before
