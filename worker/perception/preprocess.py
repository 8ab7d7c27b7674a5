"""Preprocessing: outlier removal, voxel downsampling, centring, normals and FPFH features.

All neighbourhood sizes are multiples of the voxel size ``v`` (metres), as in Open3D's
registration examples:

=====================  =========  ==================================================
parameter              value      why
=====================  =========  ==================================================
normal radius          2 v        ~ 12 neighbours on a downsampled surface
FPFH radius            5 v        enough context for a distinctive histogram
outlier radius         -          statistical: 20 neighbours, 2.0 standard deviations
=====================  =========  ==================================================
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .cloud import Cloud, from_o3d, to_o3d

log = logging.getLogger(__name__)

#: Default voxel size (metres) for household objects seen by a Kinect at ~1 m.
DEFAULT_VOXEL = 0.004
NORMAL_RADIUS_FACTOR = 2.0
FPFH_RADIUS_FACTOR = 5.0
NORMAL_MAX_NN = 30
FPFH_MAX_NN = 100


@dataclass(frozen=True)
class Prepared:
    """A cloud ready for registration: downsampled, with normals and FPFH features."""

    cloud: Cloud
    pcd: o3d.geometry.PointCloud
    fpfh: o3d.pipelines.registration.Feature
    voxel: float

    def __len__(self) -> int:
        return len(self.cloud)


def remove_outliers(cloud: Cloud, nb_neighbors: int = 20, std_ratio: float = 2.0) -> Cloud:
    """Statistical outlier removal (points far from their neighbours' mean distance)."""
    if len(cloud) <= nb_neighbors:
        return cloud
    _, idx = to_o3d(cloud).remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    return cloud.select(np.asarray(idx, dtype=np.int64))


def voxel_downsample(cloud: Cloud, voxel: float) -> Cloud:
    """Average points (colours, normals) per voxel of side ``voxel``."""
    down = from_o3d(to_o3d(cloud).voxel_down_sample(voxel))
    if down.normals is not None:
        n = np.linalg.norm(down.normals, axis=1, keepdims=True)
        down = Cloud(down.points, down.colors, {}, down.normals / np.maximum(n, 1e-12))
    return down


def centre(cloud: Cloud) -> tuple[Cloud, np.ndarray]:
    """The cloud moved so its centroid is at the origin, and the 4×4 transform that did it."""
    t = np.eye(4)
    t[:3, 3] = -cloud.points.mean(axis=0)
    return cloud.transformed(t), t


def estimate_normals(cloud: Cloud, voxel: float, viewpoint: np.ndarray | None = None) -> Cloud:
    """Normals from a radius-``2v`` neighbourhood, oriented towards ``viewpoint``.

    The default viewpoint is the origin, i.e. the sensor for a cloud in its camera frame.
    """
    pc = to_o3d(Cloud(cloud.points, cloud.colors))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS_FACTOR * voxel, max_nn=NORMAL_MAX_NN))
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    pc.orient_normals_towards_camera_location(vp)
    return Cloud(cloud.points, cloud.colors, dict(cloud.meta), np.asarray(pc.normals).copy())


def fpfh(pcd: o3d.geometry.PointCloud, voxel: float) -> o3d.pipelines.registration.Feature:
    """FPFH features with a ``5v`` radius."""
    # Open3D's stubs list ``indices`` as required; it is optional (all points) in the library itself.
    return o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=FPFH_RADIUS_FACTOR * voxel, max_nn=FPFH_MAX_NN)
    )


def adaptive_voxel(cloud: Cloud, voxel: float, max_points: int) -> float:
    """The smallest voxel ``voxel · 1.25^k`` (k ≥ 0) that leaves at most ``max_points`` points.

    Keeps registration time bounded for large objects and full-density clouds; the same ladder
    for every cloud means two clouds of similar size land on the same voxel.
    """
    v = voxel
    for _ in range(20):
        if len(to_o3d(Cloud(cloud.points)).voxel_down_sample(v).points) <= max_points:
            return v
        v *= 1.25
    return v


def prepare(cloud: Cloud, voxel: float = DEFAULT_VOXEL, viewpoint: np.ndarray | None = None,
            outliers: bool = True) -> Prepared:
    """Downsample to ``voxel``, drop outliers, and compute normals (if absent) and FPFH.

    A cloud that already carries normals (a merged model) keeps them (averaged per voxel);
    otherwise they are estimated on the downsampled cloud and oriented towards ``viewpoint``.
    """
    down = voxel_downsample(cloud, voxel)
    if outliers:
        down = remove_outliers(down)
    if down.normals is None:
        down = estimate_normals(down, voxel, viewpoint)
    pcd = to_o3d(down)
    return Prepared(down, pcd, fpfh(pcd, voxel), voxel)
