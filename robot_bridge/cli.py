"""``crowdgrasp bridge``: run one robot's bridge (simulated PR2, or a proxy to a real robot)."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import signal
from pathlib import Path

import click

from robot_bridge.config import BridgeConfig, TopicNames, default_objects_dir

log = logging.getLogger(__name__)


def _size(value: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError as exc:
        raise click.BadParameter("expected WIDTHxHEIGHT, e.g. 320x240") from exc
    if not (16 <= width <= 1920 and 16 <= height <= 1080):
        raise click.BadParameter("camera size out of range")
    return width, height


def _topics(overrides: tuple[str, ...]) -> TopicNames:
    known = {f.name for f in dataclasses.fields(TopicNames)}
    values: dict[str, str] = {}
    for item in overrides:
        field, _, name = item.partition("=")
        if field not in known or not name.startswith("/"):
            raise click.BadParameter(f"{item!r}: expected FIELD=/name with FIELD one of {', '.join(sorted(known))}",
                                     param_hint="--topic")
        values[field] = name
    return TopicNames(**values)


@click.command("bridge")
@click.option("--robot-id", required=True, help="The backend's id for this robot; MACs name it as dest 'robot:<id>'.")
@click.option("--sim", "use_sim", is_flag=True, help="Serve the simulated PR2 (the default).")
@click.option("--upstream", metavar="WS_URL", help="Proxy to this rosbridge_server of a real robot (kind ros).")
@click.option("--ros2", "use_ros2", is_flag=True, help="Join the robot's ROS 2 graph as an rclpy node (crowdgrasp[ros2]).")
@click.option("--domain-id", type=click.IntRange(0, 232), help="ROS 2 domain id with --ros2 [$ROS_DOMAIN_ID, else 0].")
@click.option("--port", type=int, default=9090, show_default=True, help="Port to listen on (0: any free port).")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--backend-url", envvar="CROWDGRASP_BACKEND_URL", help="Where grasp records go (…/api/v1/grasps).")
@click.option("--robot-token", envvar="CROWDGRASP_ROBOT_TOKEN", help="Bearer token of this robot at the backend.")
@click.option("--secret", envvar="CROWDGRASP_ROBOT_SECRET", required=True, help="Shared MAC secret of this robot.")
@click.option("--spool-dir", type=click.Path(path_type=Path), help="Grasp spool and table state [var/bridge-<robot-id>].")
@click.option("--upstream-secret", envvar="CROWDGRASP_UPSTREAM_SECRET", help="rosauth secret of the upstream rosbridge, if it uses one.")
@click.option("--objects-dir", type=click.Path(path_type=Path, file_okay=False), help="Scanned object meshes (sim).")
@click.option("--camera-size", default="320x240", show_default=True, help="Streamed camera resolution (sim).")
@click.option("--camera-fps", type=float, default=15.0, show_default=True, help="Streamed camera frame rate (sim).")
@click.option("--seed", type=int, help="Random seed for object placement and highlighted sections (sim).")
@click.option("--topic", "topic_overrides", multiple=True, metavar="FIELD=NAME",
              help="Override a topic or service name, e.g. head_points=/camera/depth/points (see TopicNames).")
@click.option("--controller-topic", "controller_topics", multiple=True, metavar="PATTERN",
              help="A topic (fnmatch pattern) the controller may publish; repeat for more. Default: the teleop "
                   "page's command topics and /relay/*. '*' allows any topic (a simulated robot only).")
def bridge(robot_id: str, use_sim: bool, upstream: str | None, use_ros2: bool, domain_id: int | None, port: int, host: str, backend_url: str | None,
           robot_token: str | None, secret: str, spool_dir: Path | None, upstream_secret: str | None,
           objects_dir: Path | None, camera_size: str, camera_fps: float, seed: int | None,
           topic_overrides: tuple[str, ...], controller_topics: tuple[str, ...]) -> None:
    """Serve a robot over rosbridge v2 to authenticated browsers, and post its grasp records."""
    if sum((use_sim, bool(upstream), use_ros2)) > 1:
        raise click.UsageError("give one of --sim, --upstream and --ros2")
    if domain_id is not None and not use_ros2:
        raise click.UsageError("--domain-id goes with --ros2")
    if use_ros2:
        from robot_bridge.ros2.runtime import require_rclpy

        try:
            require_rclpy()
        except RuntimeError as exc:
            raise click.ClickException(str(exc)) from exc
    if upstream and not upstream.startswith(("ws://", "wss://")):
        raise click.BadParameter("must be a ws:// or wss:// URL", param_hint="--upstream")
    if backend_url and not robot_token:
        raise click.UsageError("--backend-url needs --robot-token (or CROWDGRASP_ROBOT_TOKEN)")
    width, height = _size(camera_size)
    config = BridgeConfig(
        robot_id=robot_id, secret=secret, port=port, host=host, kind="ros2" if use_ros2 else "ros" if upstream else "sim",
        upstream_url=upstream, domain_id=domain_id,
        upstream_secret=upstream_secret, backend_url=backend_url, robot_token=robot_token,
        spool_dir=spool_dir or Path("var") / f"bridge-{robot_id}", objects_dir=objects_dir or default_objects_dir(),
        camera_width=width, camera_height=height, camera_fps=camera_fps, seed=seed, topics=_topics(topic_overrides),
        controller_topics=controller_topics or None,
    )
    try:
        asyncio.run(_serve(config))
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc


async def _serve(config: BridgeConfig) -> None:
    from robot_bridge.app import run_bridge

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    await run_bridge(config, stop)
    log.info("bridge stopped")
