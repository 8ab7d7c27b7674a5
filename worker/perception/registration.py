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

**Upright registration** (:func:`register_upright`). When both clouds know which way is up (a
grasp record's cloud is in the robot base frame; a rendered view carries its camera pose), two
views of an object resting on a table in the same rest pose differ only by a turn about the
vertical and a translation. Searching those four degrees of freedom, instead of six, rules out
the alignments that tip a partial view over onto a similar-looking face, which are the wrong
registrations that fit best (and so the false merges the merge metrics cannot see). Views in
different rest poses do not register this way and stay apart as separate models of the object.

=================================  ======  =====================================
parameter                          value   role
=================================  ======  =====================================
hypotheses                         4000    pairs of FPFH correspondences
correspondence inlier bound        1.5 v   scores a hypothesis
pair length / height agreement     1.5 v   a pair must be rigid and level
shortest pair (horizontal)         4 v     shorter pairs fix the turn poorly
upright ICP maximum correspondence 2 v     point-to-plane, yaw + translation only
upright ICP Tukey width            1 v     robust to the unshared parts
starts refined                     3 + 1   RANSAC's best distinct turns, and the
                                           best turned end for end: 10 ICP
                                           iterations each, then the winner's 30
distinct turns                     20°     apart, to count as another start
=================================  ======  =====================================

Each start gets a few upright ICP iterations, and the one that then explains most of the target
(the share of its points within 1.5 v of the base, then the smaller mean distance) is refined to
the end. RANSAC scores a hypothesis before refinement, and on a long, nearly symmetric object (a
knife, a marker, a screwdriver) the hypothesis with most matches is often the object turned end for
end or slid 1–4 cm along itself: refined, it fits worse than the right one. On the benchmark's
30 × 10 build this took the default tree's merges from 134 to 163 and its models per rest pose from
1.63 to 1.28, with 1 of the 163 merges wrong (docs/perception.md, "Compact, correct models").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .preprocess import Prepared

log = logging.getLogger(__name__)
reg = o3d.pipelines.registration

RANSAC_DISTANCE_FACTOR = 1.5
FGR_DISTANCE_FACTOR = 1.5
ICP_DISTANCE_FACTOR = 1.5
COARSE_ICP_DISTANCE_FACTOR = 3.0
RANSAC_MAX_ITERATIONS = 20_000
RANSAC_CONFIDENCE = 0.999
UPRIGHT_HYPOTHESES = 4000
UPRIGHT_INLIER_FACTOR = 1.5
UPRIGHT_PAIR_TOLERANCE_FACTOR = 1.5
UPRIGHT_MIN_PAIR_FACTOR = 4.0
UPRIGHT_ICP_DISTANCE_FACTOR = 2.0
UPRIGHT_ICP_TUKEY_FACTOR = 1.0
UPRIGHT_ICP_ITERATIONS = 40
UPRIGHT_STARTS = 3
UPRIGHT_SCREEN_ITERATIONS = 10
UPRIGHT_DISTINCT_DEGREES = 20.0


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


# --- upright (4-DoF) registration ----------------------------------------------------------------

def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation (3×3) taking the unit vector ``up`` onto +z."""
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, z)
    s, c = float(np.linalg.norm(axis)), float(np.dot(u, z))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def _yaw(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def upright_ransac_starts(target_pts: np.ndarray, base_pts: np.ndarray, target_fpfh: np.ndarray,
                          base_fpfh: np.ndarray, voxel: float, hypotheses: int = UPRIGHT_HYPOTHESES, seed: int = 0,
                          starts: int = UPRIGHT_STARTS) -> list[tuple[float, np.ndarray]]:
    """Yaws and translations taking ``target_pts`` onto ``base_pts`` (both with +z up), by RANSAC:
    the best ``starts`` hypotheses whose turns lie at least :data:`UPRIGHT_DISTINCT_DEGREES` apart,
    best first, as ``(yaw, translation)``.

    Each target point is matched to the base point of nearest FPFH; a hypothesis comes from two
    matches that are rigid and level (equal length and height difference within ``1.5 v``), and
    scores the matches it brings within ``1.5 v``.
    """
    rng = np.random.default_rng(seed)
    _, nn = cKDTree(base_fpfh).query(target_fpfh, k=1)
    a, b = target_pts, base_pts[nn]
    n = len(a)
    i, j = rng.integers(n, size=hypotheses), rng.integers(n, size=hypotheses)
    da, db = a[j] - a[i], b[j] - b[i]
    la, lb = np.hypot(da[:, 0], da[:, 1]), np.hypot(db[:, 0], db[:, 1])
    tol = UPRIGHT_PAIR_TOLERANCE_FACTOR * voxel
    keep = np.nonzero((np.abs(la - lb) < tol) & (la > UPRIGHT_MIN_PAIR_FACTOR * voxel)
                      & (np.abs(da[:, 2] - db[:, 2]) < tol))[0]
    if len(keep) == 0:
        return [(0.0, b.mean(axis=0) - a.mean(axis=0))]
    theta = np.arctan2(db[keep, 1], db[keep, 0]) - np.arctan2(da[keep, 1], da[keep, 0])
    c, s = np.cos(theta), np.sin(theta)
    ma, mb = (a[i[keep]] + a[j[keep]]) / 2, (b[i[keep]] + b[j[keep]]) / 2
    t = mb - np.stack([c * ma[:, 0] - s * ma[:, 1], s * ma[:, 0] + c * ma[:, 1], ma[:, 2]], axis=1)
    bound2 = (UPRIGHT_INLIER_FACTOR * voxel) ** 2
    scores = []
    for lo in range(0, len(keep), 256):  # score hypotheses in blocks (memory ~ 256 × n)
        cc, ss, tt = c[lo:lo + 256, None], s[lo:lo + 256, None], t[lo:lo + 256]
        dx = cc * a[None, :, 0] - ss * a[None, :, 1] + tt[:, 0:1] - b[None, :, 0]
        dy = ss * a[None, :, 0] + cc * a[None, :, 1] + tt[:, 1:2] - b[None, :, 1]
        dz = a[None, :, 2] + tt[:, 2:3] - b[None, :, 2]
        scores.append(((dx * dx + dy * dy + dz * dz) < bound2).sum(axis=1))
    order = np.argsort(-np.concatenate(scores), kind="stable")  # ties: the earlier hypothesis, as before
    chosen: list[int] = []
    distinct = np.radians(UPRIGHT_DISTINCT_DEGREES)
    for k in order:
        if all(abs(np.angle(np.exp(1j * (theta[k] - theta[j])))) >= distinct for j in chosen):
            chosen.append(int(k))
            if len(chosen) == starts:
                break
    return [(float(theta[k]), t[k].copy()) for k in chosen]


def upright_icp(target_pts: np.ndarray, base_pts: np.ndarray, base_normals: np.ndarray, voxel: float,
                yaw: float, translation: np.ndarray, iterations: int = UPRIGHT_ICP_ITERATIONS,
                tree: cKDTree | None = None) -> tuple[float, np.ndarray]:
    """Point-to-plane ICP over yaw and translation only (Tukey-weighted, width ``1 v``); ``tree``, the
    base points' k-d tree, when the caller has one."""
    tree = cKDTree(base_pts) if tree is None else tree
    theta, t = float(yaw), np.asarray(translation, dtype=np.float64).copy()
    width = UPRIGHT_ICP_TUKEY_FACTOR * voxel
    for _ in range(iterations):
        p = target_pts @ _yaw(theta).T + t
        d, idx = tree.query(p, distance_upper_bound=UPRIGHT_ICP_DISTANCE_FACTOR * voxel)
        ok = np.isfinite(d)
        if ok.sum() < 10:
            break
        pp, q, nrm = p[ok], base_pts[idx[ok]], base_normals[idx[ok]]
        r = ((pp - q) * nrm).sum(axis=1)
        w = np.where(np.abs(r) < width, (1 - (r / width) ** 2) ** 2, 0.0)
        jac = np.column_stack([nrm[:, 1] * pp[:, 0] - nrm[:, 0] * pp[:, 1], nrm])
        step = np.linalg.solve((jac * w[:, None]).T @ jac + 1e-12 * np.eye(4), -(jac * w[:, None]).T @ r)
        # the step turns the current points about the origin, then moves them
        theta += step[0]
        t = _yaw(step[0]) @ t + step[1:]
        if np.abs(step).max() < 1e-7:
            break
    return theta, t


def refine_best_start(target_pts: np.ndarray, base_pts: np.ndarray, base_normals: np.ndarray, voxel: float,
                      starts: list[tuple[float, np.ndarray]]) -> tuple[float, np.ndarray]:
    """Refine each start by :func:`upright_icp`; the one explaining most of the target wins (share of
    its points within 1.5 v of the base, then the smaller mean distance capped at 2 v; ties: the earlier)."""
    tree = cKDTree(base_pts)
    best: tuple[tuple[float, float], float, np.ndarray] | None = None
    for yaw, t in starts:
        # a few iterations tell the starts apart; only the winner is refined to the end
        yaw, t = upright_icp(target_pts, base_pts, base_normals, voxel, yaw, t, UPRIGHT_SCREEN_ITERATIONS, tree)
        d, _ = tree.query(target_pts @ _yaw(yaw).T + t)
        key = (float((d < ICP_DISTANCE_FACTOR * voxel).mean()), -float(np.minimum(d, 2 * voxel).mean()))
        if best is None or key > best[0]:
            best = (key, yaw, t)
    assert best is not None
    return upright_icp(target_pts, base_pts, base_normals, voxel, best[1], best[2],
                       UPRIGHT_ICP_ITERATIONS - UPRIGHT_SCREEN_ITERATIONS, tree)


def register_upright(target: Prepared, base: Prepared, up_target: np.ndarray, up_base: np.ndarray,
                     seed: int | None = 0, hypotheses: int = UPRIGHT_HYPOTHESES) -> Registration:
    """Register ``target`` onto ``base`` by a turn about the vertical and a translation.

    ``up_target`` and ``up_base`` are each cloud's up direction in its own frame. The returned
    transformation maps T's frame into B's, like :func:`register`.
    """
    v = base.voxel
    ut, ub = rotation_to_z(up_target), rotation_to_z(up_base)
    tp, bp = target.cloud.points @ ut.T, base.cloud.points @ ub.T
    bn = base.cloud.normals @ ub.T if base.cloud.normals is not None else np.asarray(base.pcd.normals) @ ub.T
    starts = upright_ransac_starts(tp, bp, np.asarray(target.fpfh.data).T, np.asarray(base.fpfh.data).T, v,
                                   hypotheses, 0 if seed is None else int(seed), UPRIGHT_STARTS)
    centre = tp.mean(axis=0)
    yaw0, t0 = starts[0]
    placed = _yaw(yaw0) @ centre + t0
    starts.append((yaw0 + np.pi, placed - _yaw(yaw0 + np.pi) @ centre))  # end for end, about the same place
    yaw, t = refine_best_start(tp, bp, bn, v, starts)
    aligned = np.eye(4)
    aligned[:3, :3], aligned[:3, 3] = _yaw(yaw), t
    to_z_t, from_z_b = np.eye(4), np.eye(4)
    to_z_t[:3, :3], from_z_b[:3, :3] = ut, ub.T
    transformation = from_z_b @ aligned @ to_z_t
    ev = reg.evaluate_registration(target.pcd, base.pcd, ICP_DISTANCE_FACTOR * v, transformation)
    return Registration(transformation, float(ev.fitness), float(ev.inlier_rmse), "upright")
