"""A plain rclpy node with its own context, spun on a daemon thread: any program on the robot's graph.

The tests' robot-side nodes and the DDS benchmark's measuring node are Probes; nothing of the bridge's
protocol code is used, so what they see is what any ROS 2 node would.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


def spin_until_shutdown(executor: Any, owner: str, stopped: Callable[[], bool]) -> None:
    """``executor.spin()`` until the executor or its context shuts down, or ``stopped()``.

    rclpy 9.1 builds each wait set from a copy of the nodes' QoS event handlers: one whose subscription was
    destroyed meanwhile (a browser unsubscribing, a QoS re-match, a short-lived probe subscription) raises
    InvalidHandle out of spin(), which would leave the node deaf to DDS for good; the next wait set no
    longer holds it, so spinning goes on.
    """
    from rclpy.exceptions import InvalidHandle
    from rclpy.executors import ExternalShutdownException

    while not stopped():
        try:
            executor.spin()
            return
        except ExternalShutdownException:
            return
        except InvalidHandle as exc:
            log.info("ROS 2 executor of %s: an entity was destroyed while it waited (%s); spinning on", owner, exc)
        except Exception:  # noqa: BLE001 - logged; the owner stays up for what does not need DDS
            log.exception("ROS 2 executor of %s stopped", owner)
            return


class Probe:
    """One rclpy node ``name`` (own context) on ``domain_id``, spun by a SingleThreadedExecutor on a thread."""

    def __init__(self, name: str, domain_id: int) -> None:
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")  # before rclpy loads
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.name = name
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._closed = False
        self.thread = threading.Thread(target=spin_until_shutdown, args=(self.executor, name, lambda: self._closed),
                                       name=f"probe-{name}", daemon=True)
        self.thread.start()

    def close(self) -> None:
        """Stop spinning and destroy the node and its context; idempotent."""
        if self._closed:
            return
        self._closed = True
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(5)
        self.node.destroy_node()
        self.context.try_shutdown()
