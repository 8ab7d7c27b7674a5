"""ROS 2 test set-up: DDS on loopback, a domain id of this run's own, and plain rclpy nodes (Probes) in threads.

The environment is set at import, before any test (or child process it starts) loads rclpy, so
every participant of this run discovers only the others of this run, on 127.0.0.1.
"""

from __future__ import annotations

import os
import sys
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from robot_bridge.ros2.domain import claim_domain
from robot_bridge.ros2.probe import Probe

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# a domain claimed for this run (an exclusive lock held until pytest exits): two runs at once on this
# machine (two engineers, or a run beside `make bench`) never share one; never the default 0.
# CROWDGRASP_TEST_ROS_DOMAIN_ID names one by hand instead (unclaimed: the person chose it).
_CHOSEN = os.environ.get("CROWDGRASP_TEST_ROS_DOMAIN_ID")
DOMAIN_CLAIM = None if _CHOSEN else claim_domain()
os.environ["ROS_DOMAIN_ID"] = _CHOSEN or str(DOMAIN_CLAIM.domain_id if DOMAIN_CLAIM else 0)
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridge"))  # bridge_helpers

DOMAIN_ID = int(os.environ["ROS_DOMAIN_ID"])


@pytest.fixture()
def make_rclpy_node() -> Iterator[Callable[..., Probe]]:
    """A factory of plain rclpy nodes on this run's domain; all are shut down after the test."""
    nodes: list[Probe] = []

    def make(name: str | None = None, domain_id: int = DOMAIN_ID) -> Probe:
        node = Probe(name or f"plain_{uuid.uuid4().hex[:8]}", domain_id)
        nodes.append(node)
        return node

    yield make
    for node in nodes:
        node.close()


@pytest.fixture()
def rclpy_node(make_rclpy_node: Callable[..., Probe]) -> Probe:
    """One plain rclpy node on this run's domain."""
    return make_rclpy_node()
