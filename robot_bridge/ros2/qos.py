"""QoS the way a ROS 2 user expects it: match what the graph's publishers offer.

A subscription must be compatible with every publisher it should hear: a reliable subscription never
matches a best-effort publisher, and a transient-local one never matches a volatile publisher. So the
bridge subscribes best-effort if any publisher is best-effort, and transient-local (receiving what a
latched publisher such as /tf_static or /robot_description holds) only when every publisher is.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

DEFAULT_DEPTH = 10
LATCHED_DEPTH = 1  # what a ROS 1 latched topic holds: the last message


def subscription_qos(publishers: Iterable[Any], depth: int = DEFAULT_DEPTH) -> Any:
    """A QoSProfile for a subscription compatible with ``publishers`` (rclpy TopicEndpointInfo)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    offered = [info.qos_profile for info in publishers]
    best_effort = any(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    if latched:
        # keep every latched message the publishers hold (a /tf_static per publisher, not only the last)
        depth = max([depth, *(q.depth for q in offered if q.history == HistoryPolicy.KEEP_LAST)])
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(depth, 1),
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def publisher_qos(latch: bool, depth: int = DEFAULT_DEPTH) -> Any:
    """A reliable publisher; ``latch`` (rosbridge's advertise flag) makes it transient-local, depth 1."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=LATCHED_DEPTH if latch else max(depth, 1),
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latch else DurabilityPolicy.VOLATILE,
    )


def describe(qos: Any) -> str:
    """``reliable/transient_local/10`` for logs."""
    return f"{qos.reliability.name.lower()}/{qos.durability.name.lower()}/{qos.depth}"
