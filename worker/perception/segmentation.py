"""Tabletop segmentation of a whole scene: dominant plane removal and Euclidean clustering.

1. downsample the scene to ``v`` (default 5 mm) and fit the dominant plane by RANSAC
   (inlier distance ``2 v``);
2. keep the points on the sensor's side of the plane, between ``2 v`` and ``max_height`` above it;
3. cluster them by Euclidean distance (DBSCAN with ``eps = 2.5 v``, i.e. connected components of
   the ``2.5 v`` neighbourhood graph, with ``min_points`` 3), dropping clusters with fewer than
   ``min_cluster_points`` points or a diameter above ``max_object_extent``;
4. map each cluster back to the scene's full-resolution points.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .cloud import MAX_SCENE_EXTENT_M, Cloud, to_o3d, validate
from .errors import CloudError
from .preprocess import voxel_downsample

log = logging.getLogger(__name__)

SCENE_VOXEL = 0.005
PLANE_DISTANCE_FACTOR = 2.0
CLUSTER_EPS_FACTOR = 2.5


@dataclass
class Segment:
    cloud: Cloud
    indices: np.ndarray  # into the validated scene's points
    centroid: np.ndarray
    bbox_min: np.ndarray
    bbox_max: np.ndarray

    def to_dict(self) -> dict:
        return {"points": int(len(self.cloud)), "centroid": self.centroid.tolist(),
                "bbox_min": self.bbox_min.tolist(), "bbox_max": self.bbox_max.tolist()}


@dataclass
class TabletopResult:
    plane: np.ndarray  # (a, b, c, d), a x + b y + c z + d = 0, sensor side positive
    segments: list[Segment]
    scene: Cloud


def segment_tabletop(scene: Cloud, voxel: float = SCENE_VOXEL, *, viewpoint: np.ndarray | None = None,
                     max_height: float = 0.4, min_cluster_points: int = 200, max_object_extent: float = 0.6,
                     seed: int = 0) -> TabletopResult:
    """Split a tabletop scene into object clusters (largest first)."""
    scene = validate(scene, require_color=False, max_extent_m=MAX_SCENE_EXTENT_M, name="scene")
    down = voxel_downsample(Cloud(scene.points, scene.colors), voxel)
    if len(down) < 50:
        raise CloudError(f"scene: only {len(down)} points after downsampling, too few for a table", "too_few")
    o3d.utility.random.seed(seed)
    plane, inliers = to_o3d(down).segment_plane(PLANE_DISTANCE_FACTOR * voxel, 3, 1000)
    plane = np.asarray(plane, dtype=np.float64)
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    if plane[:3] @ vp + plane[3] < 0:
        plane = -plane
    plane = plane / np.linalg.norm(plane[:3])
    height = scene.points @ plane[:3] + plane[3]
    above = (height > PLANE_DISTANCE_FACTOR * voxel) & (height < max_height)
    cand = scene.select(above)
    cand_idx = np.flatnonzero(above)
    if len(cand) == 0:
        return TabletopResult(plane, [], scene)
    cdown = voxel_downsample(Cloud(cand.points, cand.colors), voxel)
    labels = np.asarray(to_o3d(cdown).cluster_dbscan(eps=CLUSTER_EPS_FACTOR * voxel, min_points=3))
    # every full-resolution point takes the cluster of its nearest downsampled point
    dist, nn = cKDTree(cdown.points).query(cand.points, k=1)
    full = np.where(dist < CLUSTER_EPS_FACTOR * voxel, labels[nn], -1)
    segments = []
    for lab in range(int(labels.max()) + 1 if len(labels) else 0):
        sel = np.flatnonzero(full == lab)
        if len(sel) < min_cluster_points:
            continue
        pts = cand.points[sel]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        if np.linalg.norm(hi - lo) > max_object_extent:
            continue
        segments.append(Segment(cand.select(sel), cand_idx[sel], pts.mean(axis=0), lo, hi))
    segments.sort(key=lambda s: -len(s.cloud))
    log.info("tabletop: plane %s, %d segments", np.round(plane, 3).tolist(), len(segments))
    return TabletopResult(plane, segments, scene)
