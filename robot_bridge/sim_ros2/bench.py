"""The DDS half of ``python -m robot_bridge.bench``: the sim as its own ROS 2 process, measured by a plain rclpy node.

Measured as the in-process figures are: pose goal published -> first ``/joint_states`` message
showing the arm moving; frames per second received with the head camera watched; the render
process's CPU time per frame.
"""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robot_bridge.bench import ARM_JOINTS, HEAD_CAMERA, Latency, children, cpu_seconds, stop_process
from robot_bridge.ros2.domain import DomainClaim, claim_domain
from robot_bridge.ros2.probe import Probe

log = logging.getLogger(__name__)

READY = re.compile(r"simulated PR2 ready as ROS 2 node")


def bench_domain() -> tuple[int, DomainClaim | None]:
    """``$CROWDGRASP_BENCH_ROS_DOMAIN_ID`` (unclaimed: chosen by hand), else a domain claimed as the tests
    claim theirs (robot_bridge.ros2.domain), so a benchmark never shares one with a test run."""
    value = os.environ.get("CROWDGRASP_BENCH_ROS_DOMAIN_ID", "")
    if value.isdigit():
        return int(value), None
    claim = claim_domain()
    return claim.domain_id, claim


class SimRos2Process:
    """``crowdgrasp sim --ros2`` on ``domain_id``, its log drained on a thread."""

    def __init__(self, domain_id: int, width: int, height: int, fps: float, spool: Path) -> None:
        env = {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "crowdgrasp.cli", "sim", "--ros2", "--domain-id", str(domain_id), "--camera-size",
             f"{width}x{height}", "--camera-fps", str(fps), "--spool-dir", str(spool), "--seed", "1"],
            env=env, stderr=subprocess.PIPE, text=True,
        )
        self._ready = threading.Event()
        self._tail: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()
        if not self._ready.wait(120):
            self.stop()
            raise RuntimeError("crowdgrasp sim --ros2 did not get ready: " + "".join(self._tail[-20:]))

    def _drain(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            self._tail = [*self._tail[-50:], line]
            if READY.search(line):
                self._ready.set()

    def stop(self) -> None:
        stop_process(self.process)


@dataclass
class DdsStream:
    fps: float
    render_ms_cpu_per_frame: float


def measure_stream(probe: Probe, seconds: float, sim_pid: int) -> DdsStream:
    """Head camera frames per second received over DDS, and the render process's CPU per frame."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CompressedImage

    arrivals: list[float] = []
    subscription = probe.node.create_subscription(CompressedImage, HEAD_CAMERA, lambda _: arrivals.append(time.monotonic()),
                                                  QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    try:
        deadline = time.monotonic() + 20
        while len(arrivals) < 5 and time.monotonic() < deadline:  # warm up: discovery, first renders
            time.sleep(0.05)
        render_pids = children(sim_pid)
        cpu_start, start = sum(cpu_seconds(c) for c in render_pids), time.monotonic()
        time.sleep(seconds)
        frames = sum(1 for t in arrivals if t >= start)
        cpu = sum(cpu_seconds(c) for c in render_pids) - cpu_start
    finally:
        probe.node.destroy_subscription(subscription)
    return DdsStream(frames / seconds, cpu * 1000 / max(frames, 1))


def measure_joint_state_rate(probe: Probe, seconds: float) -> float:
    from sensor_msgs.msg import JointState

    arrivals: list[float] = []
    subscription = probe.node.create_subscription(JointState, "/joint_states", lambda _: arrivals.append(time.monotonic()), 10)
    try:
        deadline = time.monotonic() + 20
        while not arrivals and time.monotonic() < deadline:
            time.sleep(0.05)
        start = time.monotonic()
        time.sleep(seconds)
        return sum(1 for t in arrivals if t >= start) / seconds
    finally:
        probe.node.destroy_subscription(subscription)


class _ArmWatch:
    """The left arm's joint positions from /joint_states, and when they first moved from a reference."""

    def __init__(self) -> None:
        self.latest: np.ndarray | None = None
        self.reference: np.ndarray | None = None
        self.moved_at = 0.0
        self.moved = threading.Event()

    def __call__(self, message: Any) -> None:
        received = time.perf_counter()
        names = list(message.name)
        arm = np.array([message.position[names.index(n)] for n in ARM_JOINTS])
        self.latest = arm
        if self.reference is not None and not self.moved.is_set() and np.max(np.abs(arm - self.reference)) > 1e-4:
            self.moved_at = received
            self.moved.set()

    def wait_still(self, timeout: float = 8.0) -> None:
        deadline = time.monotonic() + timeout
        while self.latest is None and time.monotonic() < deadline:
            time.sleep(0.01)
        previous, still_since = self.latest, time.monotonic()
        while time.monotonic() < deadline:
            time.sleep(0.02)
            current = self.latest
            if previous is not None and current is not None and np.max(np.abs(current - previous)) > 2e-5:
                still_since = time.monotonic()
            previous = current
            if time.monotonic() - still_since > 0.25:
                return


def measure_goal_latency(probe: Probe, samples: int) -> Latency:
    """PoseStamped published on /l_arm_pose_goal -> first /joint_states showing the arm moving."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState

    watch = _ArmWatch()
    subscription = probe.node.create_subscription(JointState, "/joint_states", watch, 10)
    publisher = probe.node.create_publisher(PoseStamped, "/l_arm_pose_goal", 10)
    results: list[float] = []
    missed = 0
    try:
        deadline = time.monotonic() + 20
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        for n in range(samples + 2):
            watch.wait_still()
            goal = PoseStamped()
            goal.header.frame_id = "base_link"
            goal.pose.position.x, goal.pose.position.y = 0.45, 0.25
            goal.pose.position.z = 0.72 + 0.03 * (n % 2)  # two nearby poses over the table, as in-process
            goal.pose.orientation.y, goal.pose.orientation.w = 0.7071068, 0.7071068
            watch.moved.clear()
            watch.reference = None if watch.latest is None else watch.latest.copy()
            started = time.perf_counter()
            publisher.publish(goal)
            if not watch.moved.wait(5):
                log.warning("DDS goal %d: no joint-state change within 5 s", n)
                missed += 1
                continue
            if n >= 2:  # the first moves come from the tucked pose: not typical
                results.append((watch.moved_at - started) * 1000)
            watch.reference = None
    finally:
        probe.node.destroy_subscription(subscription)
        probe.node.destroy_publisher(publisher)
    return Latency(results, missed)


@dataclass
class DdsFigures:
    joint_state_hz: float
    latency: Latency
    small: DdsStream
    large: DdsStream


def measure(seconds: float, samples: int, spool: Path) -> DdsFigures:
    """Two sim processes in turn (320x240, then 640x480 cameras), as the in-process section runs two bridges."""
    domain_id, claim = bench_domain()
    try:
        return _measure_on(domain_id, seconds, samples, spool)
    finally:
        if claim is not None:
            claim.release()


def _measure_on(domain_id: int, seconds: float, samples: int, spool: Path) -> DdsFigures:
    log.info("ROS 2 sim process on domain %d: joint states, latency, 320x240 stream", domain_id)
    probe = Probe("crowdgrasp_bench", domain_id)
    try:
        sim = SimRos2Process(domain_id, 320, 240, 30.0, spool / "dds-a")
        try:
            rate = measure_joint_state_rate(probe, 2.0)
            latency = measure_goal_latency(probe, samples)
            small = measure_stream(probe, seconds, sim.process.pid)
        finally:
            sim.stop()
        log.info("ROS 2 sim process: 640x480 stream")
        sim = SimRos2Process(domain_id, 640, 480, 30.0, spool / "dds-b")
        try:
            large = measure_stream(probe, seconds, sim.process.pid)
        finally:
            sim.stop()
    finally:
        probe.close()
    return DdsFigures(rate, latency, small, large)
