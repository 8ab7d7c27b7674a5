"""The PR2 robot profile on ROS 2: one ``RobotState`` feeding the browser adapter and the grasp source.

``bridge --ros2`` attaches it (the default robot profile) to the bridge's LocalGraph; the grasp
recorder reads the returned source.
"""

from __future__ import annotations

from dataclasses import dataclass

from robot_bridge.config import BridgeConfig
from robot_bridge.graph import LocalGraph
from robot_bridge.ros2.grasp_source import Ros2GraspSource
from robot_bridge.ros2.pr2_adapter import Notify, Pr2Adapter
from robot_bridge.ros2.robot_state import RobotState
from robot_bridge.ros2.runtime import Ros2Runtime


@dataclass
class Pr2OnRos2:
    robot: RobotState
    adapter: Pr2Adapter
    source: Ros2GraspSource

    async def stop(self) -> None:
        await self.adapter.stop()
        await self.source.stop()
        await self.robot.stop()


async def attach_pr2(runtime: Ros2Runtime, graph: LocalGraph, config: BridgeConfig, notify: Notify | None = None) -> Pr2OnRos2:
    """Subscribe to the PR2's DDS topics and register its browser interface on ``graph`` (runtime started)."""
    robot = RobotState(runtime, config.topics, config.ros2_types)
    adapter = Pr2Adapter(runtime, graph, robot, config.topics, config.ros2_types, tf_hz=config.tf_hz, notify=notify)
    source = Ros2GraspSource(runtime, robot, config.topics, config.ros2_types)
    await robot.start()
    await adapter.start()
    await source.start()
    return Pr2OnRos2(robot, adapter, source)
