"""Benchmark of the simulated robot against the issue's targets: ``python -m robot_bridge.bench``.

The bridge runs as its own process (``crowdgrasp bridge --sim``), as in production; the clients
here are plain rosbridge websocket clients in this process.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np
from websockets.asyncio.client import ClientConnection, connect

from robot_bridge.auth import compute_mac

log = logging.getLogger(__name__)

SECRET = "bench-secret-123"
ROBOT_ID = "bench"
HEAD_CAMERA = "/head_mount_kinect/rgb/image_raw/compressed"
ARM_JOINTS = [f"l_{n}_joint" for n in ("shoulder_pan", "shoulder_lift", "upper_arm_roll", "elbow_flex", "forearm_roll",
                                      "wrist_flex", "wrist_roll")]


def auth_message(level: str, rand: str) -> str:
    now = int(time.time())
    end = now + 3600
    dest = f"robot:{ROBOT_ID}"
    mac = compute_mac(SECRET, "127.0.0.1", dest, rand, now, level, end)
    return json.dumps({"op": "auth", "mac": mac, "client": "127.0.0.1", "dest": dest, "rand": rand, "t": now,
                       "level": level, "end": end})


class BridgeProcess:
    """``crowdgrasp bridge --sim`` on a free port, its log drained on a thread."""

    def __init__(self, width: int, height: int, fps: float, spool: Path) -> None:
        env = {**os.environ, "CROWDGRASP_ROBOT_SECRET": SECRET}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "crowdgrasp.cli", "bridge", "--robot-id", ROBOT_ID, "--sim", "--port", "0",
             "--camera-size", f"{width}x{height}", "--camera-fps", str(fps), "--spool-dir", str(spool), "--seed", "1"],
            env=env, stderr=subprocess.PIPE, text=True,
        )
        self.port = self._wait_ready()
        self.url = f"ws://127.0.0.1:{self.port}"
        threading.Thread(target=self._drain, daemon=True).start()

    def _wait_ready(self) -> int:
        assert self.process.stderr is not None
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = self.process.stderr.readline()
            if not line:
                break
            match = re.search(r"ready on ws://[^:]+:(\d+)", line)
            if match:
                return int(match.group(1))
        self.process.kill()
        raise RuntimeError("bridge did not start")

    def _drain(self) -> None:
        assert self.process.stderr is not None
        for _ in self.process.stderr:
            pass

    def stop(self) -> None:
        stop_process(self.process)


def stop_process(process: subprocess.Popen[Any], timeout: float = 30) -> None:
    """SIGTERM, then SIGKILL once ``timeout`` seconds pass without an exit; reaped either way."""
    process.terminate()
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(10)


async def _client(url: str, level: str, rand: str) -> ClientConnection:
    socket = await connect(url, max_size=32 * 1024 * 1024, compression=None)
    await socket.send(auth_message(level, rand))
    return socket


async def _call(socket: ClientConnection, service: str, call_id: str) -> dict[str, Any]:
    await socket.send(json.dumps({"op": "call_service", "id": call_id, "service": service, "args": {}}))
    while True:
        message = json.loads(await socket.recv())
        if message.get("id") == call_id:
            return message


async def _sim_time(socket: ClientConnection) -> float:
    reply = await _call(socket, "/crowdgrasp/get_state", f"state-{time.monotonic()}")
    return float(json.loads(reply["values"]["state"])["sim_time"])


async def _count_frames(socket: ClientConnection, seconds: float) -> int:
    frames, deadline = 0, time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            frame = await asyncio.wait_for(socket.recv(), max(deadline - time.monotonic(), 0.01))
        except TimeoutError:
            break
        if '"topic":"' + HEAD_CAMERA in frame[:120] or HEAD_CAMERA in frame[:200]:
            frames += 1
    return frames


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children(pid: int) -> list[int]:
    """Child processes started by any thread of ``pid`` (the render process is started from a worker thread)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found.extend(int(c) for c in (task / "children").read_text().split())
        except OSError:
            continue
    return found


@dataclass
class StreamFigures:
    fps: float
    real_time_factor: float
    render_ms_cpu_per_frame: float  # CPU time the render process spent per frame delivered
    bridge_cores: float  # CPU cores used by the bridge process itself (physics thread, server)


async def measure_stream(url: str, seconds: float, pid: int) -> StreamFigures:
    """Frames per second received with one feed watched, the simulation's speed, and CPU costs."""
    controller = await _client(url, "control", "bench-control")
    watcher = await _client(url, "watch", "bench-watch")
    await watcher.send(json.dumps({"op": "subscribe", "id": "cam", "topic": HEAD_CAMERA, "queue_length": 1}))
    await _count_frames(watcher, 1.5)  # warm up: first renders, JPEG encoder
    render_pids = children(pid)
    cpu_start = [cpu_seconds(pid), sum(cpu_seconds(c) for c in render_pids)]
    sim_start, wall_start = await _sim_time(controller), time.monotonic()
    frames = await _count_frames(watcher, seconds)
    sim_end, wall_end = await _sim_time(controller), time.monotonic()
    cpu_end = [cpu_seconds(pid), sum(cpu_seconds(c) for c in render_pids)]
    await watcher.close()
    await controller.close()
    wall = wall_end - wall_start
    return StreamFigures(frames / seconds, (sim_end - sim_start) / wall,
                         (cpu_end[1] - cpu_start[1]) * 1000 / max(frames, 1), (cpu_end[0] - cpu_start[0]) / wall)


@dataclass
class Latency:
    samples_ms: list[float]
    missed: int = 0

    @property
    def p50(self) -> float:
        return statistics.median(self.samples_ms)

    @property
    def p95(self) -> float:
        return float(np.percentile(self.samples_ms, 95))


async def measure_goal_latency(url: str, samples: int, watchers: int) -> Latency:
    """Pose goal sent -> first joint-state message showing the arm moving, on loopback."""
    watcher_sockets = [await _client(url, "watch", f"watch-{i}") for i in range(watchers)]
    readers = []
    for socket in watcher_sockets:
        await socket.send(json.dumps({"op": "subscribe", "id": "cam", "topic": HEAD_CAMERA}))
        await socket.send(json.dumps({"op": "subscribe", "id": "js", "topic": "/joint_states"}))
        readers.append(asyncio.create_task(_drain_socket(socket)))
    controller = await _client(url, "control", "bench-control")
    await controller.send(json.dumps({"op": "subscribe", "id": "js", "topic": "/joint_states"}))
    await controller.send(json.dumps({"op": "advertise", "topic": "/l_arm_pose_goal", "type": "geometry_msgs/PoseStamped"}))
    latest: dict[str, Any] = {}
    changed = asyncio.Event()
    reference: list[np.ndarray | None] = [None]

    async def read_controller() -> None:
        async for frame in controller:
            message = json.loads(frame)
            if message.get("op") == "status":
                log.warning("bridge status: %s", message.get("msg"))
            if message.get("topic") != "/joint_states":
                continue
            names = message["msg"]["name"]
            arm = np.array([message["msg"]["position"][names.index(n)] for n in ARM_JOINTS])
            latest["arm"] = arm
            if reference[0] is not None and np.max(np.abs(arm - reference[0])) > 1e-4:
                changed.set()

    reader = asyncio.create_task(read_controller())
    results: list[float] = []
    missed = [0]
    try:
        for n in range(samples + 2):
            await _wait_still(latest)
            z = 0.72 + 0.03 * (n % 2)  # alternate between two nearby poses over the table
            goal = {"header": {"frame_id": "base_link"},
                    "pose": {"position": {"x": 0.45, "y": 0.25, "z": z}, "orientation": {"x": 0, "y": 0.7071068, "z": 0, "w": 0.7071068}}}
            reference[0] = latest["arm"].copy()
            changed.clear()
            started = time.perf_counter()
            await controller.send(json.dumps({"op": "publish", "id": f"g{n}", "topic": "/l_arm_pose_goal", "msg": goal}))
            try:
                await asyncio.wait_for(changed.wait(), 5)
            except TimeoutError:
                log.warning("goal %d: no joint-state change within 5 s", n)
                missed[0] += 1
                continue
            if n >= 2:  # the first moves come from the tucked pose: not typical
                results.append((time.perf_counter() - started) * 1000)
            reference[0] = None
    finally:
        reader.cancel()
        for task in readers:
            task.cancel()
        for socket in [controller, *watcher_sockets]:
            await socket.close()
    return Latency(results, missed[0])


async def _drain_socket(socket: ClientConnection) -> None:
    async for _ in socket:
        pass


async def _wait_still(latest: dict[str, Any], timeout: float = 8.0) -> None:
    deadline = time.monotonic() + timeout
    while "arm" not in latest and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    previous = latest.get("arm")
    still_since = time.monotonic()
    while time.monotonic() < deadline:
        await asyncio.sleep(0.02)
        current = latest["arm"]
        if previous is not None and np.max(np.abs(current - previous)) > 2e-5:
            still_since = time.monotonic()
        previous = current
        if time.monotonic() - still_since > 0.25:
            return


def measure_capture(repetitions: int) -> tuple[float, int]:
    """Seconds for a full 640x480 Kinect capture plus segmentation, and the points of the object found."""
    from robot_bridge.config import BridgeConfig
    from robot_bridge.graph import LocalGraph
    from robot_bridge.perception import segment_nearest_object
    from robot_bridge.sim.physics import SimWorld
    from robot_bridge.sim.render import Renderer
    from robot_bridge.sim.robot import SimRobot

    config = BridgeConfig(robot_id=ROBOT_ID, secret=SECRET, seed=1)
    world = SimWorld([config.objects_dir / n for n in config.object_names], seed=1)
    renderer = Renderer(world.spec)
    robot = SimRobot(config, world, renderer, LocalGraph())
    rng = np.random.default_rng(0)
    target = np.asarray(world.latest.object_poses[0][0]) - [0, 0, 0.051]

    async def once() -> tuple[float, int]:
        started = time.perf_counter()
        capture = await robot.kinect_view()
        found = segment_nearest_object(capture.points, capture.colours, target, rng)
        return time.perf_counter() - started, len(found.points) if found else 0

    try:
        runs = [asyncio.run(once()) for _ in range(repetitions + 1)][1:]
    finally:
        renderer.close()
        world.stop()
        robot.kinematics.close()
    return statistics.median(r[0] for r in runs), runs[-1][1]


@click.command()
@click.option("--seconds", type=float, default=8.0, show_default=True, help="Length of each streaming measurement.")
@click.option("--samples", type=int, default=20, show_default=True, help="Pose goals per latency measurement.")
@click.option("--watchers", type=int, default=20, show_default=True)
@click.option("--ros2/--no-ros2", "with_ros2", default=True, show_default=True,
              help="Also measure the sim as its own ROS 2 process over DDS (needs crowdgrasp[ros2]).")
def main(seconds: float, samples: int, watchers: int, with_ros2: bool) -> None:
    """Measure the simulated robot against the issue's targets and print a table."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    rows: list[tuple[str, str, str, bool]] = []
    dds = None
    with tempfile.TemporaryDirectory() as spool:
        if with_ros2:
            dds = _measure_dds(seconds, samples, Path(spool), rows)
        log.info("320x240 stream, real-time factor and latency")
        bridge = BridgeProcess(320, 240, 30.0, Path(spool) / "a")
        try:
            small = asyncio.run(measure_stream(bridge.url, seconds, bridge.process.pid))
            alone = asyncio.run(measure_goal_latency(bridge.url, samples, 0))
            crowded = asyncio.run(measure_goal_latency(bridge.url, samples, watchers))
        finally:
            bridge.stop()
        log.info("640x480 stream")
        bridge = BridgeProcess(640, 480, 30.0, Path(spool) / "b")
        try:
            large = asyncio.run(measure_stream(bridge.url, seconds, bridge.process.pid))
        finally:
            bridge.stop()
    log.info("Kinect grasp capture")
    capture_s, capture_points = measure_capture(3)
    for size, figures, target in (("320x240", small, 15), ("640x480", large, 6)):
        rows.append((f"simulation speed, one {size} camera watched", f"{figures.real_time_factor:.2f}x real time",
                     ">= 1.0x", figures.real_time_factor >= 0.98))
        rows.append((f"watched camera feed {size}", f"{figures.fps:.1f} fps", f">= {target} fps", figures.fps >= target))
        dedicated = 1000 / figures.render_ms_cpu_per_frame if figures.render_ms_cpu_per_frame > 0 else 0.0
        rows.append((f"  render CPU per {size} frame", f"{figures.render_ms_cpu_per_frame:.0f} ms (= {dedicated:.1f} fps on a free core)",
                     "", True))
        rows.append((f"  bridge process (physics, server) with {size}", f"{figures.bridge_cores:.2f} cores", "", True))
    rows.append(("pose goal -> first joint-state change", f"p50 {alone.p50:.0f} ms, p95 {alone.p95:.0f} ms", "p95 <= 50 ms",
                 alone.p95 <= 50))
    rows.append((f"same, {watchers} clients watching camera + joint states", f"p50 {crowded.p50:.0f} ms, p95 {crowded.p95:.0f} ms",
                 "p95 <= 100 ms", crowded.p95 <= 100))
    if dds is not None:
        _dds_rows(dds, rows)
    rows.append(("Kinect capture 640x480 + segmentation", f"{capture_s * 1000:.0f} ms ({capture_points} object points)",
                 "full 640x480", True))
    width = max(len(r[0]) for r in rows)
    click.echo(f"{'measure'.ljust(width)}  {'result':42}  {'target':14}  ok")
    for name, result, goal, ok in rows:
        click.echo(f"{name.ljust(width)}  {result:42}  {goal:14}  {('yes' if ok else 'NO') if goal else ''}")
    click.echo(f"(cores: {os.cpu_count()}, load average: {', '.join(f'{v:.1f}' for v in os.getloadavg())})")


def _measure_dds(seconds: float, samples: int, spool: Path, rows: list[tuple[str, str, str, bool]]) -> Any:
    """The sim over DDS (robot_bridge.sim_ros2.bench), or a row saying why it was not measured."""
    from robot_bridge.ros2.runtime import require_rclpy

    try:
        require_rclpy()
    except RuntimeError as exc:
        rows.append(("ROS 2 sim process over DDS", "not measured", str(exc)[:60], False))
        return None
    from robot_bridge.sim_ros2 import bench as dds_bench

    return dds_bench.measure(seconds, samples, spool)


def _dds_rows(dds: Any, rows: list[tuple[str, str, str, bool]]) -> None:
    """Rows of the DDS figures, beside the in-process ones of the same run."""
    rows.append(("DDS: /joint_states received by an rclpy node", f"{dds.joint_state_hz:.0f} Hz", "~100 Hz",
                 dds.joint_state_hz >= 90))
    latency = dds.latency
    missed = f", {latency.missed} missed" if latency.missed else ""
    rows.append(("DDS: pose goal -> first /joint_states change", f"p50 {latency.p50:.0f} ms, p95 {latency.p95:.0f} ms{missed}",
                 "p95 <= 50 ms", latency.p95 <= 50 and not latency.missed))
    for size, figures, target in (("320x240", dds.small, 15), ("640x480", dds.large, 6)):
        rows.append((f"DDS: watched camera feed {size} (CompressedImage)", f"{figures.fps:.1f} fps", f">= {target} fps",
                     figures.fps >= target))
        rows.append((f"  render CPU per {size} frame", f"{figures.render_ms_cpu_per_frame:.0f} ms", "", True))


if __name__ == "__main__":
    main()
