"""Tabletop segmentation of a Kinect view, as the real robot does it (no simulator masks).

Plane by RANSAC, points above it clustered by Euclidean distance (scipy cKDTree), the robot's own
gripper and forearm removed by a box self-filter, and the cluster nearest a query point chosen.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

KINECT_RANGE = (0.5, 4.0)  # metres; outside it the Kinect reports no depth
KINECT_BASELINE_M = 0.075
KINECT_DISPARITY_FOCAL_PX = 580.0
DISPARITY_SUBPIXEL = 8.0


def kinect_depth_noise(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Kinect v1 depth: axial noise (Nguyen, Izadi & Lovell 2012), 1/8-pixel disparity steps, range limits."""
    z = depth.astype(np.float64)
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    z = z + rng.normal(size=z.shape) * sigma
    disparity = KINECT_BASELINE_M * KINECT_DISPARITY_FOCAL_PX / np.maximum(z, 1e-3)
    disparity = np.round(disparity * DISPARITY_SUBPIXEL) / DISPARITY_SUBPIXEL
    z = KINECT_BASELINE_M * KINECT_DISPARITY_FOCAL_PX / np.maximum(disparity, 1e-6)
    z[(depth < KINECT_RANGE[0]) | (depth > KINECT_RANGE[1])] = np.nan
    return z.astype(np.float32)


def transform_points(points: np.ndarray, position: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """Apply the pose (position, xyzw quaternion) of a frame to points expressed in it."""
    return points @ Rotation.from_quat(orientation).as_matrix().T + np.asarray(position)


@dataclass(frozen=True)
class Plane:
    normal: np.ndarray  # unit, pointing up (+z of the base frame)
    offset: float  # normal . p + offset = 0 on the plane

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset


def fit_table_plane(points: np.ndarray, rng: np.random.Generator, iterations: int = 200, threshold: float = 0.01,
                    sample: int = 6000) -> Plane | None:
    """The dominant near-horizontal plane (RANSAC on a subsample, then least squares on its inliers)."""
    if len(points) < 100:
        return None
    subset = points[rng.choice(len(points), size=min(sample, len(points)), replace=False)]
    best_count = 0
    best: tuple[np.ndarray, float] | None = None
    for _ in range(iterations):
        a, b, c = subset[rng.choice(len(subset), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal /= norm
        if abs(normal[2]) < 0.9:  # the table is horizontal in the base frame
            continue
        if normal[2] < 0:
            normal = -normal
        offset = -float(normal @ a)
        count = int(np.count_nonzero(np.abs(subset @ normal + offset) < threshold))
        if count > best_count:
            best_count, best = count, (normal, offset)
    if best is None:
        return None
    normal, offset = best
    inliers = points[np.abs(points @ normal + offset) < threshold]
    centre = inliers.mean(axis=0)
    _, _, vt = np.linalg.svd(inliers - centre, full_matrices=False)
    refined = vt[2] if vt[2][2] > 0 else -vt[2]
    return Plane(refined, -float(refined @ centre))


@dataclass(frozen=True)
class SelfFilterBox:
    """An oriented box on a robot link: points inside are the robot, not the scene."""

    link: str
    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float]


def gripper_filter_boxes(side: str, gap: float) -> tuple[list[SelfFilterBox], list[SelfFilterBox]]:
    """PR2 gripper and forearm envelope (in ``{side}_gripper_palm_link``), and the grasp region kept inside it."""
    palm = f"{side}_gripper_palm_link"
    half_gap = max(gap / 2, 0.0)
    robot = [
        SelfFilterBox(palm, (0.095, 0.0, 0.0), (0.115, half_gap + 0.025, 0.04)),  # palm and fingers
        SelfFilterBox(palm, (-0.2, 0.0, 0.0), (0.22, 0.065, 0.065)),  # wrist and forearm
    ]
    keep = [SelfFilterBox(palm, (0.17, 0.0, 0.0), (0.04, max(half_gap - 0.003, 0.0), 0.04))]
    return robot, keep


def _inside(points: np.ndarray, box: SelfFilterBox, link_poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    if box.link not in link_poses:  # no transform for that link: nothing to filter
        return np.zeros(len(points), dtype=bool)
    position, orientation = link_poses[box.link]
    rotation = Rotation.from_quat(orientation).as_matrix()
    local = (points - np.asarray(position)) @ rotation - np.asarray(box.centre)
    return np.all(np.abs(local) <= np.asarray(box.half_extents), axis=1)


def self_filter(points: np.ndarray, robot: list[SelfFilterBox], keep: list[SelfFilterBox],
                link_poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Mask of points that are not the robot."""
    on_robot = np.zeros(len(points), dtype=bool)
    for box in robot:
        on_robot |= _inside(points, box, link_poses)
    for box in keep:
        on_robot &= ~_inside(points, box, link_poses)
    return ~on_robot


def euclidean_clusters(points: np.ndarray, tolerance: float = 0.012, min_points: int = 15) -> list[np.ndarray]:
    """Index arrays of connected components under ``tolerance`` (PCL's EuclideanClusterExtraction)."""
    if len(points) == 0:
        return []
    pairs = cKDTree(points).query_pairs(tolerance, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points)))
    count, labels = connected_components(graph, directed=False)
    order = np.argsort(labels, kind="stable")
    boundaries = np.flatnonzero(np.diff(labels[order])) + 1
    clusters = [c for c in np.split(order, boundaries) if len(c) >= min_points]
    return sorted(clusters, key=len, reverse=True)


def voxel_downsample(points: np.ndarray, colours: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (the first) per voxel; keeps clustering fast on full-resolution views."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[first], colours[first]


@dataclass(frozen=True)
class Segmentation:
    points: np.ndarray
    colours: np.ndarray
    centroid: np.ndarray
    clusters: int


def segment_nearest_object(points: np.ndarray, colours: np.ndarray, near: np.ndarray, rng: np.random.Generator,
                           robot_boxes: list[SelfFilterBox] | None = None, keep_boxes: list[SelfFilterBox] | None = None,
                           link_poses: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                           max_height: float = 0.6, max_distance: float = 0.15,
                           table_height_range: tuple[float, float] = (0.25, 1.3), merge_margin: float = 0.02) -> Segmentation | None:
    """The object cluster nearest ``near`` (base frame), from a whole view in the base frame.

    Points outside ``table_height_range`` (base-frame z) are cropped first so the floor never wins
    the plane fit, as tabletop detectors crop their workspace.
    """
    finite = np.all(np.isfinite(points), axis=1) & (points[:, 2] > table_height_range[0]) & (points[:, 2] < table_height_range[1] + max_height)
    points, colours = points[finite], colours[finite]
    plane = fit_table_plane(points, rng)
    if plane is None:
        log.info("segmentation: no table plane found")
        return None
    height = plane.height(points)
    table = points[np.abs(height) < 0.01]
    lo, hi = table[:, :2].min(axis=0) - 0.05, table[:, :2].max(axis=0) + 0.05
    above = (height > 0.008) & (height < max_height) & np.all((points[:, :2] >= lo) & (points[:, :2] <= hi), axis=1)
    points, colours = points[above], colours[above]
    if robot_boxes and link_poses is not None:
        mask = self_filter(points, robot_boxes, keep_boxes or [], link_poses)
        points, colours = points[mask], colours[mask]
    if len(points) == 0:
        return None
    sparse_points, _ = voxel_downsample(points, colours, 0.004)
    clusters = euclidean_clusters(sparse_points)
    if not clusters:
        return None
    distances = [float(np.min(np.linalg.norm(sparse_points[c] - near, axis=1))) for c in clusters]
    best = int(np.argmin(distances))
    if distances[best] > max_distance:
        log.info("segmentation: nearest cluster is %.2f m away", distances[best])
        return None
    # the fingers can cut a held object into fragments: keep every cluster about as near as the best
    chosen_clusters = [c for c, d in zip(clusters, distances) if d <= distances[best] + merge_margin]
    # map the chosen sparse clusters back to the full-resolution points near them
    chosen = sparse_points[np.concatenate(chosen_clusters)]
    distance, _ = cKDTree(chosen).query(points, distance_upper_bound=0.008)
    member = np.isfinite(distance)
    return Segmentation(points[member], colours[member], points[member].mean(axis=0), len(clusters))
