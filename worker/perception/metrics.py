"""The seven merge metrics of Kent, Behrooz and Chernova (ICRA 2014), eqs. 1–7, as written.

B is the base cloud, T the target cloud and R the result of registering T onto B (so the
registered target's points live in B's frame). ``nn(p, X)`` is the nearest neighbour of ``p`` in
``X``; as in the paper, nearest neighbours of B's points are looked up in the *registered* target.
``δ`` is the overlap distance threshold (default ``1.5 v``, the ICP correspondence distance).
Colours are RGB in [0, 1]; ``distanceRGB`` is the Euclidean distance in that cube, and
``r + g + b`` sums lie in [0, 3].

========  ====  =================================================================================
metric    eq.   definition
========  ====  =================================================================================
overlap   (1)   ``|{i : |b_i − nn(b_i, T)| < δ}| / |B|``
d_err     (2)   ``(1/|B|) Σ_i distanceXYZ(b_i, nn(b_i, T))``
c_err     (3)   mean ``distanceRGB(b_n, nn(b_n, T))`` over the overlapping points ``n`` of (1)
c_avg     (4)   ``|avg(b.r+b.g+b.b) − avg(t.r+t.g+t.b)|``
c_dev     (5)   ``|stdev(b.r+b.g+b.b) − stdev(t.r+t.g+t.b)|`` (population standard deviation)
size      (6)   ``||B| − |T||``
spread    (7)   ``|max_{i≠j} |b_i − b_j| − max_{k≠l} |t_k − t_l||`` (exact cloud diameters)
========  ====  =================================================================================

Beyond the paper, :func:`extra_features` gives four inputs the extended merge classifier may use
(:data:`EXTRA_NAMES`), each a multiple of the voxel size ``v`` or a fraction, so they mean the same
at any resolution:

============  =====================================================================================
feature       definition
============  =====================================================================================
fitness       the registration's own score: share of T's points with a point of B within 1.5 v
rmse          the registration's inlier RMSE over ``v``
noise         per-pair noise estimate: the larger of the two clouds' median distance of a point to
              the plane of its 12 nearest neighbours, over ``v`` (Kinect noise grows with range)
d_err_noise   ``d_err`` over the noise estimate (in metres): how far the merge's error is above the
              sensor's own scatter, which a fixed ``d_err`` threshold cannot tell apart
============  =====================================================================================

The diameter in (7) is computed exactly without the O(n²) loop: the farthest pair of a point set
is a pair of its convex-hull vertices, so only hull vertices are compared (with planar and
collinear sets handled in their own dimension).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from .cloud import Cloud

METRIC_NAMES: tuple[str, ...] = ("overlap", "d_err", "c_err", "c_avg", "c_dev", "size", "spread")
#: Inputs beyond the paper's seven (see the module's docstring); the extended classifier's features
#: are ``METRIC_NAMES + EXTRA_NAMES``.
EXTRA_NAMES: tuple[str, ...] = ("fitness", "rmse", "noise", "d_err_noise")
EXTENDED_NAMES: tuple[str, ...] = METRIC_NAMES + EXTRA_NAMES
#: Neighbours of the local plane in the noise estimate.
NOISE_NEIGHBOURS = 12
DELTA_FACTOR = 1.5


@dataclass(frozen=True)
class MergeMetrics:
    """The seven metrics of a candidate merge (paper eqs. 1–7)."""

    overlap: float
    d_err: float
    c_err: float
    c_avg: float
    c_dev: float
    size: float
    spread: float
    #: the inputs beyond the paper's (:data:`EXTRA_NAMES`), where the caller computed them
    extra: dict[str, float] = field(default_factory=dict, compare=False)

    def as_vector(self, names: tuple[str, ...] = METRIC_NAMES) -> np.ndarray:
        """The values of ``names`` (default the seven); a missing extra feature is NaN."""
        return np.array([getattr(self, k) if k in METRIC_NAMES else self.extra.get(k, float("nan")) for k in names],
                        dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        """The seven metrics, then any extra features."""
        out = {k: float(v) for k, v in asdict(self).items() if k in METRIC_NAMES}
        return out | {k: float(v) for k, v in self.extra.items()}


def _pairwise_max(points: np.ndarray, chunk: int = 2048) -> float:
    best = 0.0
    for s in range(0, len(points), chunk):
        block = points[s:s + chunk]
        d2 = ((block[:, None, :] - points[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def diameter(points: np.ndarray) -> float:
    """The largest distance between two points of the set (0 for fewer than two points)."""
    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    if len(pts) < 2:
        return 0.0
    if len(pts) <= 64:
        return _pairwise_max(pts)
    centred = pts - pts.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    tol = max(s[0], 1e-300) * 1e-9
    rank = int((s > tol).sum())
    if rank == 1:
        proj = centred @ vt[0]
        return float(proj.max() - proj.min())
    coords = centred @ vt[:rank].T  # exact isometry onto the set's own span
    try:
        hull = ConvexHull(coords)
        verts = coords[hull.vertices]
    except QhullError:
        verts = coords
    return _pairwise_max(verts)


def _color_sum(colors: np.ndarray | None) -> np.ndarray:
    if colors is None:
        raise ValueError("colour metrics need colours on both clouds")
    return colors.sum(axis=1)


def merge_metrics(base: Cloud, registered_target: Cloud, delta: float) -> MergeMetrics:
    """Eqs. 1–7 for ``base`` (B) and ``registered_target`` (R: T already moved into B's frame).

    Clouds without colour give NaN colour metrics (c_err, c_avg, c_dev).
    """
    b, r = base.points, registered_target.points
    dist, idx = cKDTree(r).query(b, k=1)
    close = dist < delta
    overlap = float(close.mean())
    d_err = float(dist.mean())
    base_colors, target_colors = base.colors, registered_target.colors
    if base_colors is not None and target_colors is not None:
        if close.any():
            c_err = float(np.linalg.norm(base_colors[close] - target_colors[idx[close]], axis=1).mean())
        else:
            c_err = float(np.sqrt(3.0))  # no overlapping pair: the largest possible RGB distance
        bs, ts = _color_sum(base_colors), _color_sum(target_colors)
        c_avg = float(abs(bs.mean() - ts.mean()))
        c_dev = float(abs(bs.std() - ts.std()))
    else:
        c_err = c_avg = c_dev = float("nan")
    size = float(abs(len(b) - len(r)))
    spread = float(abs(diameter(b) - diameter(r)))
    return MergeMetrics(overlap, d_err, c_err, c_avg, c_dev, size, spread)


def noise_estimate(points: np.ndarray, neighbours: int = NOISE_NEIGHBOURS) -> float:
    """Median distance of a point to the least-squares plane of its ``neighbours`` nearest points
    (metres): the sensor's scatter about the surface, since at 1–2 v spacing a smooth object is
    locally flat."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) <= neighbours:
        return 0.0
    _, idx = cKDTree(pts).query(pts, k=neighbours)
    local = pts[idx] - pts[idx].mean(axis=1, keepdims=True)
    # the smallest singular value over sqrt(k) is the RMS distance to the best-fitting plane
    smallest = np.linalg.svd(local, compute_uv=False)[:, -1]
    return float(np.median(smallest / np.sqrt(neighbours)))


def extra_features(metrics: MergeMetrics, base: Cloud, registered_target: Cloud, fitness: float, inlier_rmse: float,
                   voxel: float) -> MergeMetrics:
    """``metrics`` with :data:`EXTRA_NAMES` filled in (see the module's docstring)."""
    noise = max(noise_estimate(base.points), noise_estimate(registered_target.points))
    return replace(metrics, extra={"fitness": float(fitness), "rmse": float(inlier_rmse) / voxel,
                                   "noise": noise / voxel, "d_err_noise": metrics.d_err / max(noise, 1e-5)})
