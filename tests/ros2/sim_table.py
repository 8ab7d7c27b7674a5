"""A known table for tests of the sim process: objects dealt here, saved where ``crowdgrasp sim`` restores them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p

from bench.grasp_eval.rig import pose_from
from robot_bridge.config import DEFAULT_OBJECTS, default_objects_dir
from robot_bridge.sim.objects import read_convex_parts
from robot_bridge.sim.scene import TABLE_TOP_Z


def lay_the_table(spool: Path, seed: int) -> dict[str, tuple[float, float, float]]:
    """Deal the objects as ``SimWorld(seed=seed)`` does and save ``spool/table-state.json``: name -> (x, y, height).

    The sim process (``--spool-dir spool``) restores them from there, so a test knows where each one lies.
    x, y are the middle of the object's footprint and height its top above the table, from its collision
    mesh where it lies (pybullet's AABB of a turned mesh is the turned box around it: 2-3 cm too tall).
    """
    from robot_bridge.sim.physics import SimWorld

    directories = [default_objects_dir() / name for name in DEFAULT_OBJECTS]
    world = SimWorld(directories, seed=seed, state_path=spool / "table-state.json", realtime=False)
    try:
        out = {}
        for name, body, directory in zip(world.spec.object_names, world.scene.objects, directories):
            base = pose_from(*map(np.asarray, p.getBasePositionAndOrientation(body, physicsClientId=world.client)))
            inertial = pose_from(*map(np.asarray, p.getDynamicsInfo(body, -1, physicsClientId=world.client)[3:5]))
            mesh_to_world = base @ np.linalg.inv(inertial)  # the base pose is the inertial frame's
            vertices = np.concatenate(read_convex_parts(directory / "collision.obj"))
            world_vertices = vertices @ mesh_to_world[:3, :3].T + mesh_to_world[:3, 3]
            low, high = world_vertices.min(axis=0), world_vertices.max(axis=0)
            out[name] = (float(low[0] + high[0]) / 2, float(low[1] + high[1]) / 2, float(high[2]) - TABLE_TOP_Z)
    finally:
        world.stop()  # saves the table state
    return out
