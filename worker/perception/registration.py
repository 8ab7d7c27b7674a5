"""Pairwise registration of a target cloud T onto a base cloud B.

Global alignment from FPFH correspondences (RANSAC, or Fast Global Registration), refined with
coloured ICP (Park et al. 2017) when both clouds have colour, point-to-plane ICP otherwise.
Distances are multiples of the voxel size ``v``:

=================================  ======  =====================================
parameter                          value   role
=================================  ======  =====================================
RANSAC correspondence distance     1.5 v   inlier bound while sampling
RANSAC edge-length checker         0.9     prunes correspondence triples early
FGR maximum correspondence         1.5 v
coarse ICP maximum correspondence  3 v     point-to-plane, widens the basin
ICP maximum correspondence         1.5 v   final (coloured) refinement
=================================  ======  =====================================
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .preprocess import Prepared

log = logging.getLogger(__name__)
reg = o3d.pipelines.registration

RANSAC_DISTANCE_FACTOR = 1.5
FGR_DISTANCE_FACTOR = 1.5
ICP_DISTANCE_FACTOR = 1.5
COARSE_ICP_DISTANCE_FACTOR = 3.0
RANSAC_MAX_ITERATIONS = 20_000
RANSAC_CONFIDENCE = 0.999


@dataclass(frozen=True)
class Registration:
    """The result of registering T onto B: ``transformation`` maps T's frame into B's."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    method: str

    def to_dict(self) -> dict:
        return {"transformation": self.transformation.tolist(), "fitness": self.fitness,
                "inlier_rmse": self.inlier_rmse, "method": self.method}


def global_registration(target: Prepared, base: Prepared, method: str = "ransac",
                        max_iterations: int = RANSAC_MAX_ITERATIONS, confidence: float = RANSAC_CONFIDENCE,
                        seed: int | None = 0) -> Registration:
    """Coarse alignment of ``target`` onto ``base`` from FPFH correspondences."""
    v = base.voxel
    if seed is not None:
        o3d.utility.random.seed(int(seed))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return _global(target, base, method, max_iterations, confidence, v)


def _global(target: Prepared, base: Prepared, method: str, max_iterations: int, confidence: float,
            v: float) -> Registration:
    if method == "fgr":
        res = reg.registration_fgr_based_on_feature_matching(
            target.pcd, base.pcd, target.fpfh, base.fpfh,
            reg.FastGlobalRegistrationOption(maximum_correspondence_distance=FGR_DISTANCE_FACTOR * v))
    elif method == "ransac":
        d = RANSAC_DISTANCE_FACTOR * v
        res = reg.registration_ransac_based_on_feature_matching(
            target.pcd, base.pcd, target.fpfh, base.fpfh, True, d,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
            reg.RANSACConvergenceCriteria(max_iterations, confidence))
    else:
        raise ValueError(f"unknown global registration method {method!r}")
    return Registration(np.asarray(res.transformation).copy(), float(res.fitness), float(res.inlier_rmse), method)


def refine(target: Prepared, base: Prepared, init: np.ndarray, max_iteration: int = 30,
           use_color: bool = True, coarse: bool = False) -> Registration:
    """ICP refinement from ``init``: coloured ICP if both clouds have colour, else point-to-plane.

    With ``coarse`` a point-to-plane pass with a ``3 v`` correspondence bound runs first, widening
    the basin of convergence of the final ``1.5 v`` pass.
    """
    d = ICP_DISTANCE_FACTOR * base.voxel
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=max_iteration)
    colored = use_color and target.pcd.has_colors() and base.pcd.has_colors()
    if coarse and colored:
        try:
            init = reg.registration_colored_icp(target.pcd, base.pcd, COARSE_ICP_DISTANCE_FACTOR * base.voxel, init,
                                                reg.TransformationEstimationForColoredICP(lambda_geometric=0.968),
                                                reg.ICPConvergenceCriteria(1e-6, 1e-6, 15)).transformation
        except RuntimeError:
            pass
    colored = use_color and target.pcd.has_colors() and base.pcd.has_colors()
    try:
        if colored:
            res = reg.registration_colored_icp(target.pcd, base.pcd, d, init,
                                               reg.TransformationEstimationForColoredICP(lambda_geometric=0.968), crit)
        else:
            res = reg.registration_icp(target.pcd, base.pcd, d, init,
                                       reg.TransformationEstimationPointToPlane(), crit)
    except RuntimeError as exc:  # too few correspondences for the normal equations
        log.debug("ICP refinement failed (%s); keeping the initial alignment", exc)
        ev = reg.evaluate_registration(target.pcd, base.pcd, d, init)
        return Registration(np.asarray(init).copy(), float(ev.fitness), float(ev.inlier_rmse), "global")
    return Registration(np.asarray(res.transformation).copy(), float(res.fitness), float(res.inlier_rmse),
                        "colored_icp" if colored else "point_to_plane_icp")


def register(target: Prepared, base: Prepared, method: str = "ransac", use_color: bool = True,
             max_iterations: int = RANSAC_MAX_ITERATIONS, seed: int | None = 0,
             init: np.ndarray | None = None) -> Registration:
    """Register ``target`` (T) onto ``base`` (B): global alignment then ICP refinement.

    With ``init`` the global step is skipped (refinement from a known pose).
    """
    if init is None:
        coarse = global_registration(target, base, method, max_iterations=max_iterations, seed=seed)
        init = coarse.transformation
    result = refine(target, base, init, use_color=use_color)
    return Registration(result.transformation, result.fitness, result.inlier_rmse,
                        f"{method}+{result.method}" if init is not None else result.method)
