"""Binary PCD files (fields x y z rgb, packed float rgb), as PCL writes them."""

from __future__ import annotations

import numpy as np


def pack_rgb(colours: np.ndarray) -> np.ndarray:
    """uint8 (N,3) colours to PCL's packed float: 0x00RRGGBB reinterpreted as float32."""
    c = np.asarray(colours, dtype=np.uint32)
    packed = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    return packed.astype(np.uint32).view(np.float32)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    value = np.asarray(packed, dtype=np.float32).view(np.uint32)
    return np.stack([(value >> 16) & 255, (value >> 8) & 255, value & 255], axis=1).astype(np.uint8)


def write_pcd(points: np.ndarray, colours: np.ndarray) -> bytes:
    count = len(points)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {count}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {count}\nDATA binary\n"
    )
    data = np.zeros(count, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    if count:
        data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
        data["rgb"] = pack_rgb(colours)
    return header.encode("ascii") + data.tobytes()


def read_pcd(blob: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Read back what ``write_pcd`` writes (binary x y z rgb)."""
    marker = b"DATA binary\n"
    end = blob.index(marker) + len(marker)
    header = blob[:end].decode("ascii")
    count = int(next(line.split()[1] for line in header.splitlines() if line.startswith("POINTS")))
    data = np.frombuffer(blob[end:end + 16 * count], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    points = np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)
    return points, unpack_rgb(data["rgb"])
