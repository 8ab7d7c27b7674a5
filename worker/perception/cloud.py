"""The :class:`Cloud` value type and input validation.

A cloud is an ``(N, 3)`` float64 array of XYZ positions in metres and, optionally, an ``(N, 3)``
float64 array of RGB colours in ``[0, 1]``. Functions here never modify their inputs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .errors import CloudError

if TYPE_CHECKING:  # Open3D loads only where a conversion needs it: the web process parses clouds too
    import open3d as o3d

log = logging.getLogger(__name__)

#: Largest bounding-box diagonal accepted for a segmented object (metres). A household object
#: larger than this is almost certainly in millimetres or centimetres passed as metres.
MAX_OBJECT_EXTENT_M = 3.0
#: Largest bounding-box diagonal accepted for a whole scene (metres).
MAX_SCENE_EXTENT_M = 30.0
#: Smallest bounding-box diagonal accepted (metres): below this the cloud is a speck, or kilometres.
MIN_EXTENT_M = 0.002
#: Fewest distinct points a usable cloud must keep.
MIN_POINTS = 10


@dataclass(frozen=True)
class Cloud:
    """XYZ points (metres) with optional RGB colours in [0, 1]."""

    points: np.ndarray
    colors: np.ndarray | None = None
    meta: dict = field(default_factory=dict, compare=False)
    normals: np.ndarray | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or (pts.size and pts.shape[1] != 3):
            raise CloudError(f"points must be an (N, 3) array, got shape {pts.shape}", "shape")
        pts = pts.reshape(-1, 3)
        object.__setattr__(self, "points", pts)
        if self.colors is not None:
            col = np.asarray(self.colors, dtype=np.float64).reshape(-1, 3)
            if len(col) != len(pts):
                raise CloudError(f"{len(col)} colours for {len(pts)} points", "shape")
            object.__setattr__(self, "colors", col)
        if self.normals is not None:
            nrm = np.asarray(self.normals, dtype=np.float64).reshape(-1, 3)
            if len(nrm) != len(pts):
                raise CloudError(f"{len(nrm)} normals for {len(pts)} points", "shape")
            object.__setattr__(self, "normals", nrm)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def has_colors(self) -> bool:
        return self.colors is not None

    def select(self, mask_or_index: np.ndarray) -> Cloud:
        """A new cloud with the selected points (boolean mask or integer index)."""
        cols = None if self.colors is None else self.colors[mask_or_index]
        nrm = None if self.normals is None else self.normals[mask_or_index]
        return Cloud(self.points[mask_or_index], cols, dict(self.meta), nrm)

    def transformed(self, transform: np.ndarray) -> Cloud:
        """A new cloud with ``transform`` (4×4, homogeneous) applied to its points."""
        t = np.asarray(transform, dtype=np.float64)
        nrm = None if self.normals is None else self.normals @ t[:3, :3].T
        return Cloud(apply_transform(self.points, t), self.colors, dict(self.meta), nrm)


def apply_transform(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply a 4×4 homogeneous transform to ``(N, 3)`` points."""
    t = np.asarray(transform, dtype=np.float64)
    return points @ t[:3, :3].T + t[:3, 3]


def concatenate(clouds: list[Cloud]) -> Cloud:
    """One cloud holding the points of all ``clouds`` (colours kept only if all have them)."""
    if not clouds:
        raise CloudError("nothing to concatenate", "empty")
    pts = np.concatenate([c.points for c in clouds])
    cols = np.concatenate([c.colors for c in clouds]) if all(c.colors is not None for c in clouds) else None
    nrm = np.concatenate([c.normals for c in clouds]) if all(c.normals is not None for c in clouds) else None
    return Cloud(pts, cols, {}, nrm)


def to_o3d(cloud: Cloud) -> o3d.geometry.PointCloud:
    """Convert to an Open3D point cloud (a copy)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    if cloud.colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.clip(cloud.colors, 0.0, 1.0))
    if cloud.normals is not None:
        pc.normals = o3d.utility.Vector3dVector(cloud.normals)
    return pc


def from_o3d(pc: o3d.geometry.PointCloud) -> Cloud:
    """Convert an Open3D point cloud into a :class:`Cloud` (a copy)."""
    pts = np.asarray(pc.points).copy()
    cols = np.asarray(pc.colors).copy() if pc.has_colors() else None
    nrm = np.asarray(pc.normals).copy() if pc.has_normals() else None
    return Cloud(pts, cols, {}, nrm)


def validate(
    cloud: Cloud,
    *,
    require_color: bool = True,
    max_extent_m: float = MAX_OBJECT_EXTENT_M,
    min_extent_m: float = MIN_EXTENT_M,
    min_points: int = MIN_POINTS,
    name: str = "cloud",
) -> Cloud:
    """Check a cloud and return a clean copy, or raise :class:`CloudError` naming the problem.

    - non-finite points (NaN / inf, e.g. the holes of an organised Kinect cloud) are dropped; if
      nothing is left the cloud is rejected as ``"nan"``;
    - an empty cloud is ``"empty"``, one point is ``"single_point"``;
    - exact duplicate points are dropped (logged); if fewer than ``min_points`` distinct points
      remain, or more than half the points were duplicates, it is ``"duplicates"``;
    - a bounding-box diagonal above ``max_extent_m`` or below ``min_extent_m`` is ``"scale"``
      (typically millimetres passed as metres);
    - ``require_color`` and no colours is ``"no_color"``.
    """
    n = len(cloud)
    if n == 0:
        raise CloudError(f"{name}: empty cloud (0 points)", "empty")
    finite = np.isfinite(cloud.points).all(axis=1)
    if not finite.all():
        kept = int(finite.sum())
        if kept == 0:
            raise CloudError(f"{name}: all {n} points are NaN or infinite", "nan")
        log.debug("%s: dropped %d non-finite points of %d", name, n - kept, n)
        cloud = cloud.select(finite)
    if cloud.colors is not None and not np.isfinite(cloud.colors).all():
        cols = np.where(np.isfinite(cloud.colors), cloud.colors, 0.5)
        cloud = Cloud(cloud.points, cols, dict(cloud.meta), cloud.normals)
    if require_color and cloud.colors is None:
        raise CloudError(f"{name}: no colour channel (need x y z rgb)", "no_color")
    if len(cloud) == 1:
        raise CloudError(f"{name}: a single point is not a cloud", "single_point")
    _, first = np.unique(cloud.points, axis=0, return_index=True)
    n_unique = len(first)
    if n_unique < len(cloud):
        if n_unique < min_points or n_unique * 2 < len(cloud):
            raise CloudError(
                f"{name}: duplicate points: only {n_unique} distinct positions among {len(cloud)} points",
                "duplicates",
            )
        log.debug("%s: dropped %d duplicate points", name, len(cloud) - n_unique)
        cloud = cloud.select(np.sort(first))
    if len(cloud) < min_points:
        raise CloudError(f"{name}: only {len(cloud)} points, need at least {min_points}", "too_few")
    extent = float(np.linalg.norm(cloud.points.max(axis=0) - cloud.points.min(axis=0)))
    if extent > max_extent_m:
        hint = " (millimetres passed as metres?)" if extent > 100 * max_extent_m / 3 else ""
        raise CloudError(
            f"{name}: absurd scale: extent {extent:.4g} m exceeds {max_extent_m} m{hint}", "scale"
        )
    if extent < min_extent_m:
        raise CloudError(f"{name}: absurd scale: extent {extent:.3g} m is below {min_extent_m} m", "scale")
    if cloud.colors is not None and (cloud.colors.min() < 0 or cloud.colors.max() > 1):
        cloud = Cloud(cloud.points, np.clip(cloud.colors, 0, 1), dict(cloud.meta), cloud.normals)
    return cloud
