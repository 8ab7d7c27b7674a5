"""Grasp poses and their statistics, carried through registration transforms.

A grasp is a 4×4 gripper pose (the tool frame) in the frame of the cloud it belongs to, with the
number of attempts and successes recorded for it (as the household-objects ``graspdb`` keeps
them). When a view is merged into a model its grasps are re-expressed in the model frame; when a
query is recognised they are re-expressed in the query cloud's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


def pose_matrix(position: np.ndarray | list[float], quaternion_xyzw: np.ndarray | list[float]) -> np.ndarray:
    """A 4×4 pose from a position and an ``(x, y, z, w)`` quaternion (ROS order)."""
    x, y, z, w = np.asarray(quaternion_xyzw, dtype=np.float64) / np.linalg.norm(quaternion_xyzw)
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = position
    return m


def pose_to_position_quaternion(pose: np.ndarray) -> tuple[list[float], list[float]]:
    """Position and ``(x, y, z, w)`` quaternion of a 4×4 pose."""
    r = np.asarray(pose, dtype=np.float64)[:3, :3]
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q = q / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return [float(v) for v in np.asarray(pose)[:3, 3]], [float(v) for v in q]


@dataclass(frozen=True)
class Grasp:
    """A gripper pose in some cloud's frame, with its attempt statistics."""

    pose: np.ndarray
    attempts: int = 1
    successes: int = 1
    grasp_id: str | None = None
    source_view: str | None = None
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        pose = np.asarray(self.pose, dtype=np.float64).reshape(4, 4)
        object.__setattr__(self, "pose", pose)
        if self.attempts < 0 or not (0 <= self.successes <= max(self.attempts, 0)):
            raise ValueError(f"grasp statistics out of range: {self.successes}/{self.attempts}")

    @property
    def success_rate(self) -> float:
        """Successes over attempts (0 for a grasp never attempted)."""
        return self.successes / self.attempts if self.attempts else 0.0

    def transformed(self, transform: np.ndarray) -> Grasp:
        """The same grasp expressed after ``transform`` (4×4) is applied to its frame."""
        return replace(self, pose=np.asarray(transform, dtype=np.float64) @ self.pose)

    def to_dict(self) -> dict:
        pos, quat = pose_to_position_quaternion(self.pose)
        return {"grasp_id": self.grasp_id, "source_view": self.source_view, "position": pos,
                "quaternion_xyzw": quat, "pose": self.pose.tolist(), "attempts": self.attempts,
                "successes": self.successes, "success_rate": self.success_rate, "meta": self.meta}

    @classmethod
    def from_dict(cls, d: dict) -> Grasp:
        pose = d.get("pose")
        if pose is None:
            pose = pose_matrix(d["position"], d["quaternion_xyzw"])
        return cls(np.asarray(pose), int(d.get("attempts", 1)), int(d.get("successes", 1)),
                   d.get("grasp_id"), d.get("source_view"), dict(d.get("meta") or {}))


def rank_grasps(grasps: list[Grasp]) -> list[Grasp]:
    """Best success rate first; among equal rates, the more often tried first."""
    return sorted(grasps, key=lambda g: (-g.success_rate, -g.attempts))


def with_statistics(grasps: list[Grasp], statistics: list[dict]) -> list[Grasp]:
    """``grasps`` with the attempts and successes that ``statistics`` (dicts with ``grasp_id``, as a
    model row keeps them, executed outcomes included) record for the same grasp ids."""
    by_id = {str(d["grasp_id"]): d for d in statistics if d.get("grasp_id") is not None}
    out = []
    for grasp in grasps:
        recorded = by_id.get(str(grasp.grasp_id)) if grasp.grasp_id is not None else None
        if recorded is None:
            out.append(grasp)
            continue
        attempts = int(recorded.get("attempts") or 0)
        out.append(replace(grasp, attempts=attempts, successes=min(int(recorded.get("successes") or 0), attempts)))
    return out
