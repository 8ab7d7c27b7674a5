"""Assembles and runs the simulated PR2 as a ROS 2 process: physics, renderer, node."""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from robot_bridge.config import BridgeConfig
from robot_bridge.ros2.runtime import Ros2Runtime, require_rclpy

if TYPE_CHECKING:
    from robot_bridge.sim.physics import SimWorld

log = logging.getLogger(__name__)

STALL_S = 10.0  # no physics step for this long: the physics thread has died (or hangs)


async def run_sim(config: BridgeConfig, domain_id: int | None, stop: asyncio.Event,
                  on_ready: Callable[[int], None] | None = None) -> None:
    """Run the sim on ROS 2 ``domain_id`` until ``stop`` is set; ``on_ready(domain_id)`` once it publishes.

    Raises RuntimeError (rclpy missing) or FileNotFoundError (object meshes missing) before anything starts.
    """
    require_rclpy()
    from robot_bridge.sim.physics import SimWorld
    from robot_bridge.sim.render import Renderer
    from robot_bridge.sim_ros2.node import NODE_NAME, SimNode

    # the sim stands in for a robot on this machine: discovery stays on loopback unless told otherwise
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    object_dirs = [config.objects_dir / name for name in config.object_names]
    missing = [str(d) for d in object_dirs if not (d / "collision.obj").exists()]
    if missing:
        raise FileNotFoundError(f"object meshes not found: {', '.join(missing)} (set CROWDGRASP_OBJECTS_DIR or --objects-dir)")
    world = await asyncio.to_thread(SimWorld, object_dirs, config.physics_hz, config.joint_state_hz, config.seed,
                                    config.spool_dir / "table-state.json", config.realtime)
    renderer = None
    runtime = Ros2Runtime(NODE_NAME, domain_id=domain_id)
    sim_node: SimNode | None = None
    try:
        renderer = await asyncio.to_thread(Renderer, world.spec)
        runtime.start(asyncio.get_running_loop())
        sim_node = await asyncio.to_thread(SimNode, runtime.node, config, world, renderer)
        sim_node.start()
        world.start()
        log.info("simulated PR2 ready as ROS 2 node /%s on domain %d", NODE_NAME, runtime.domain_id)
        if on_ready is not None:
            on_ready(runtime.domain_id)
        await until_stopped_or_stalled(world, stop)
    finally:
        if sim_node is not None:
            await asyncio.to_thread(sim_node.stop)
        await asyncio.to_thread(world.stop)  # saves the table state
        runtime.stop()
        if renderer is not None:
            await asyncio.to_thread(renderer.close)
        log.info("simulated PR2 stopped")


async def until_stopped_or_stalled(world: SimWorld, stop: asyncio.Event, stall_s: float = STALL_S) -> None:
    """Wait for ``stop``; raise RuntimeError if the physics stops stepping, so the process exits and a
    supervisor (serve, systemd) sees a dead robot instead of one that publishes a frozen state."""
    steps, since = world.steps, time.monotonic()
    while not stop.is_set():
        try:
            await asyncio.wait_for(stop.wait(), 1.0)
        except TimeoutError:
            pass
        if world.steps != steps:
            steps, since = world.steps, time.monotonic()
        elif time.monotonic() - since > stall_s:
            raise RuntimeError(f"the physics thread made no step in {stall_s:.0f} s (see its log above): stopping the sim")
