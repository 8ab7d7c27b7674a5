"""A minimal TF buffer: latest transform per frame from /tf and /tf_static, composed on lookup."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

Transform = tuple[np.ndarray, Rotation]


class TfBuffer:
    def __init__(self) -> None:
        self._parents: dict[str, tuple[str, np.ndarray, Rotation]] = {}

    def add_message(self, msg: dict[str, Any]) -> None:
        """Take a tf2_msgs/TFMessage."""
        for entry in msg.get("transforms", []):
            try:
                parent = entry["header"]["frame_id"].lstrip("/")
                child = entry["child_frame_id"].lstrip("/")
                t, r = entry["transform"]["translation"], entry["transform"]["rotation"]
                self._parents[child] = (parent, np.array([t["x"], t["y"], t["z"]], dtype=float),
                                        Rotation.from_quat([r["x"], r["y"], r["z"], r["w"]]))
            except (KeyError, TypeError, ValueError):
                continue

    def _to_root(self, frame: str) -> tuple[str, Transform]:
        position, rotation = np.zeros(3), Rotation.identity()
        seen = set()
        while frame in self._parents and frame not in seen:
            seen.add(frame)
            parent, t, r = self._parents[frame]
            position, rotation = r.apply(position) + t, r * rotation
            frame = parent
        return frame, (position, rotation)

    def lookup(self, target: str, source: str) -> tuple[np.ndarray, np.ndarray] | None:
        """Pose of ``source`` in ``target`` as (position, xyzw quaternion), or None if not connected."""
        root_a, (pa, ra) = self._to_root(target)
        root_b, (pb, rb) = self._to_root(source)
        if root_a != root_b:
            return None
        inverse = ra.inv()
        return inverse.apply(pb - pa), (inverse * rb).as_quat()

    def knows(self, frame: str) -> bool:
        return frame in self._parents
