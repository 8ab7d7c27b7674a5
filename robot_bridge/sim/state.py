"""A snapshot of the simulated world, taken on the physics thread and read everywhere else."""

from __future__ import annotations

from dataclasses import dataclass

Pose = tuple[tuple[float, float, float], tuple[float, float, float, float]]


@dataclass(frozen=True)
class Snapshot:
    """Immutable and picklable: it is also what the render process draws."""

    sim_time: float
    wall_time: float
    joint_positions: tuple[float, ...]  # by pybullet joint index
    joint_velocities: tuple[float, ...]
    joint_efforts: tuple[float, ...]
    link_poses: tuple[Pose, ...]  # world pose of each link, by link index (joint index)
    object_poses: tuple[Pose, ...]
    highlighted_section: int | None
    finger_forces: dict[str, tuple[float, float]]  # arm "l"/"r" -> (left pad, right pad) normal force, N
    gripper_gaps: dict[str, float]  # arm -> gap between the pads, m
    gripper_targets: dict[str, float]  # arm -> commanded gap, m
