"""ROS message dictionaries as rosbridge sends them (ROS 1 field names), and strict readers."""

from __future__ import annotations

import base64
import math
import time
from typing import Any

import numpy as np

_seq = {"n": 0}


def header(frame_id: str, stamp: float | None = None) -> dict[str, Any]:
    stamp = time.time() if stamp is None else stamp
    _seq["n"] += 1
    secs = int(stamp)
    return {"seq": _seq["n"], "stamp": {"secs": secs, "nsecs": int((stamp - secs) * 1e9)}, "frame_id": frame_id}


def stamp_seconds(value: dict[str, Any] | None) -> float | None:
    if not isinstance(value, dict):
        return None
    secs = value.get("secs", value.get("sec"))
    nsecs = value.get("nsecs", value.get("nanosec", 0))
    if not isinstance(secs, (int, float)):
        return None
    return float(secs) + float(nsecs or 0) * 1e-9


def number(message: dict[str, Any], key: str) -> float:
    """A finite float field; ValueError names the field otherwise."""
    value = message.get(key) if isinstance(message, dict) else None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"field '{key}' must be a number")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"field '{key}' is NaN or infinite")
    return value


def read_pose_stamped(msg: dict[str, Any]) -> tuple[str, np.ndarray, np.ndarray]:
    """(frame_id, position (3,), quaternion xyzw (4,)) from a geometry_msgs/PoseStamped."""
    head = msg.get("header") or {}
    frame = head.get("frame_id", "") if isinstance(head, dict) else ""
    if not isinstance(frame, str):
        raise ValueError("header.frame_id must be a string")
    pose = msg.get("pose")
    if not isinstance(pose, dict) or not isinstance(pose.get("position"), dict) or not isinstance(pose.get("orientation"), dict):
        raise ValueError("expected geometry_msgs/PoseStamped with pose.position and pose.orientation")
    position = np.array([number(pose["position"], k) for k in ("x", "y", "z")])
    orientation = np.array([number(pose["orientation"], k) for k in ("x", "y", "z", "w")])
    if np.linalg.norm(orientation) < 1e-6:
        raise ValueError("orientation quaternion has zero length")
    return frame.lstrip("/"), position, orientation / np.linalg.norm(orientation)


def pose_dict(position: Any, orientation: Any) -> dict[str, list[float]]:
    return {"position": [float(v) for v in position], "orientation": [float(v) for v in orientation]}


def transform_stamped(parent: str, child: str, position: Any, orientation: Any, stamp: float) -> dict[str, Any]:
    return {
        "header": header(parent, stamp),
        "child_frame_id": child,
        "transform": {
            "translation": {"x": position[0], "y": position[1], "z": position[2]},
            "rotation": {"x": orientation[0], "y": orientation[1], "z": orientation[2], "w": orientation[3]},
        },
    }


def compressed_image(frame_id: str, jpeg: bytes, stamp: float) -> dict[str, Any]:
    """sensor_msgs/CompressedImage; rosbridge carries uint8[] as base64."""
    return {"header": header(frame_id, stamp), "format": "jpeg", "data": base64.b64encode(jpeg).decode("ascii")}


def point_cloud2(frame_id: str, points: np.ndarray, colours: np.ndarray, stamp: float) -> dict[str, Any]:
    """sensor_msgs/PointCloud2, unorganised, fields x y z rgb (float32, packed rgb as PCL writes it)."""
    from robot_bridge.pcd import pack_rgb

    count = len(points)
    data = np.zeros(count, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
    data["rgb"] = pack_rgb(colours)
    fields = [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate(("x", "y", "z", "rgb"))]
    return {
        "header": header(frame_id, stamp), "height": 1, "width": count, "fields": fields, "is_bigendian": False,
        "point_step": 16, "row_step": 16 * count, "data": base64.b64encode(data.tobytes()).decode("ascii"), "is_dense": True,
    }


def read_point_cloud2(msg: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3), colours (N,3) uint8) from a sensor_msgs/PointCloud2 with x y z rgb float32 fields."""
    from robot_bridge.pcd import unpack_rgb

    raw = msg.get("data")
    data = base64.b64decode(raw) if isinstance(raw, str) else bytes(raw or b"")
    step = int(msg["point_step"])
    offsets = {f["name"]: int(f["offset"]) for f in msg["fields"]}
    records = np.frombuffer(data, dtype=np.uint8).reshape(-1, step)

    def column(name: str) -> np.ndarray:
        start = offsets[name]
        return records[:, start:start + 4].copy().view("<f4").reshape(-1)

    points = np.stack([column("x"), column("y"), column("z")], axis=1)
    colours = unpack_rgb(column("rgb")) if "rgb" in offsets else np.full((len(points), 3), 128, np.uint8)
    finite = np.all(np.isfinite(points), axis=1)
    return points[finite].astype(np.float64), colours[finite]
