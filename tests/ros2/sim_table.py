"""A known table for tests of the sim process: objects dealt here, saved where ``crowdgrasp sim`` restores them."""

from __future__ import annotations

from pathlib import Path

import pybullet as p

from robot_bridge.config import DEFAULT_OBJECTS, default_objects_dir
from robot_bridge.sim.scene import TABLE_TOP_Z


def lay_the_table(spool: Path, seed: int) -> dict[str, tuple[float, float, float]]:
    """Deal the objects as ``SimWorld(seed=seed)`` does and save ``spool/table-state.json``: name -> (x, y, height).

    The sim process (``--spool-dir spool``) restores them from there, so a test knows where each one lies.
    """
    from robot_bridge.sim.physics import SimWorld

    world = SimWorld([default_objects_dir() / name for name in DEFAULT_OBJECTS], seed=seed,
                     state_path=spool / "table-state.json", realtime=False)
    try:
        out = {}
        for name, body in zip(world.spec.object_names, world.scene.objects):
            low, high = p.getAABB(body, physicsClientId=world.client)
            out[name] = ((low[0] + high[0]) / 2, (low[1] + high[1]) / 2, high[2] - TABLE_TOP_Z)
    finally:
        world.stop()  # saves the table state
    return out
