"""``crowdgrasp sim --ros2``: the simulated PR2 as a ROS 2 robot in a process of its own."""

from __future__ import annotations

import asyncio
import logging
import signal
from pathlib import Path

import click

from robot_bridge.cli import _size
from robot_bridge.config import BridgeConfig, default_objects_dir

log = logging.getLogger(__name__)


@click.command("sim")
@click.option("--ros2", "use_ros2", is_flag=True, help="Run on a ROS 2 graph (DDS); the only mode so far.")
@click.option("--domain-id", type=click.IntRange(0, 232), help="ROS 2 domain id [$ROS_DOMAIN_ID, else 0].")
@click.option("--objects-dir", type=click.Path(path_type=Path, file_okay=False), help="Scanned object meshes.")
@click.option("--seed", type=int, help="Random seed for object placement.")
@click.option("--camera-size", default="320x240", show_default=True, help="Camera image size (Kinect cloud: 640x480).")
@click.option("--camera-fps", type=click.FloatRange(0.1, 60.0), default=15.0, show_default=True,
              help="Camera frame rate while a feed has subscribers.")
@click.option("--spool-dir", type=click.Path(path_type=Path, file_okay=False), default=Path("var/sim-ros2"),
              show_default=True, help="Where the table state is kept across restarts.")
def sim(use_ros2: bool, domain_id: int | None, objects_dir: Path | None, seed: int | None, camera_size: str,
        camera_fps: float, spool_dir: Path) -> None:
    """Simulate the PR2 and its table as a ROS 2 robot: sensors out, commands in, over DDS."""
    if not use_ros2:
        raise click.UsageError("the simulated PR2 runs in its own process only on ROS 2: add --ros2 "
                               "(for the sim inside the bridge, run 'crowdgrasp bridge --sim')")
    width, height = _size(camera_size)
    # BridgeConfig carries the simulation's settings; the sim serves no browsers, so it needs no real secret
    config = BridgeConfig(robot_id="sim", secret="unused-by-the-sim", objects_dir=objects_dir or default_objects_dir(),
                          seed=seed, camera_width=width, camera_height=height, camera_fps=camera_fps, spool_dir=spool_dir)
    try:
        asyncio.run(_serve(config, domain_id))
    except (FileNotFoundError, ValueError, OSError, RuntimeError) as exc:
        raise click.ClickException(str(exc)) from exc


async def _serve(config: BridgeConfig, domain_id: int | None) -> None:
    from robot_bridge.sim_ros2.process import run_sim

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    await run_sim(config, domain_id, stop)
