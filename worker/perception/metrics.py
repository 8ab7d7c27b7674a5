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

The diameter in (7) is computed exactly without the O(n²) loop: the farthest pair of a point set
is a pair of its convex-hull vertices, so only hull vertices are compared (with planar and
collinear sets handled in their own dimension).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from .cloud import Cloud

METRIC_NAMES: tuple[str, ...] = ("overlap", "d_err", "c_err", "c_avg", "c_dev", "size", "spread")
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

    def as_vector(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in METRIC_NAMES], dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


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
