"""The test runs' ROS 2 domain claim: two processes on one machine never get the same domain id."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from robot_bridge.ros2.domain import NoFreeDomain, claim_domain, try_claim
from tests.ros2.conftest import DOMAIN_CLAIM, DOMAIN_ID

HOLD_AND_REPORT = """
import sys, time
from pathlib import Path
from robot_bridge.ros2.domain import claim_domain
claim = claim_domain(Path(sys.argv[1]), 1, 3)
print(claim.domain_id, flush=True)
sys.stdin.readline()  # hold the claim until the test lets go
"""


def test_this_run_holds_its_domain() -> None:
    if DOMAIN_CLAIM is None:
        pytest.skip("CROWDGRASP_TEST_ROS_DOMAIN_ID names the domain by hand")
    assert os.environ["ROS_DOMAIN_ID"] == str(DOMAIN_ID) == str(DOMAIN_CLAIM.domain_id)
    assert 1 <= DOMAIN_ID <= 101
    # another claim of the same domain (here: another open file, as another process would have) is refused
    assert try_claim(DOMAIN_ID, DOMAIN_CLAIM.path.parent) is None


def test_processes_get_distinct_domains_until_none_is_left(tmp_path: Path) -> None:
    holders = [subprocess.Popen([sys.executable, "-c", HOLD_AND_REPORT, str(tmp_path)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True) for _ in range(3)]
    try:
        claimed = sorted(int(holder.stdout.readline()) for holder in holders if holder.stdout is not None)
        assert claimed == [1, 2, 3]  # three processes, three distinct ids of the three
        with pytest.raises(NoFreeDomain, match=r"every ROS 2 domain id 1\.\.3 is claimed"):
            claim_domain(tmp_path, 1, 3)
    finally:
        for holder in holders:
            holder.kill()  # a killed holder's lock goes with it: no stale claim
            holder.wait()
    again = claim_domain(tmp_path, 1, 3)
    assert again.domain_id in (1, 2, 3)
    again.release()
    free_again = try_claim(again.domain_id, tmp_path)
    assert free_again is not None  # released: free for the next run
    free_again.release()
