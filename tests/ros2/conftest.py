"""ROS 2 test set-up: DDS on loopback, a domain id of this run's own, and plain rclpy nodes in threads.

The environment is set at import, before any test (or child process it starts) loads rclpy, so
every participant of this run discovers only the others of this run, on 127.0.0.1.
"""

from __future__ import annotations

import os
import sys
import threading
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from robot_bridge.ros2.domain import claim_domain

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


class PlainNode:
    """A plain rclpy node (its own context) spun by a SingleThreadedExecutor on a daemon thread.

    It stands for any program on the robot's graph: nothing of the bridge's code is used.
    """

    def __init__(self, name: str, domain_id: int = DOMAIN_ID) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, name=f"plain-{name}", daemon=True)
        self.thread.start()
        self._closed = False

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(5)
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture()
def make_rclpy_node() -> Iterator[Callable[..., PlainNode]]:
    """A factory of plain rclpy nodes on this run's domain; all are shut down after the test."""
    nodes: list[PlainNode] = []

    def make(name: str | None = None, **kwargs: Any) -> PlainNode:
        node = PlainNode(name or f"plain_{uuid.uuid4().hex[:8]}", **kwargs)
        nodes.append(node)
        return node

    yield make
    for node in nodes:
        node.close()


@pytest.fixture()
def rclpy_node(make_rclpy_node: Callable[..., PlainNode]) -> PlainNode:
    """One plain rclpy node on this run's domain."""
    return make_rclpy_node()
