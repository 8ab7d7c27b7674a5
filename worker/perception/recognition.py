"""Recognition of a segmented cloud against object models.

For a query cloud Q the recogniser (1) ranks the models by the global descriptor of
:mod:`.descriptor` (the distance to a model is the smallest distance to any of its source views)
and keeps a shortlist of the ``shortlist`` nearest models; (2) registers Q onto each shortlisted
model with the model-building pipeline; (3) scores each registration by

    s_err = α · norm(d_err) + (1 − α) · norm(c_err)                      (paper, eq. 8)

where ``d_err`` and ``c_err`` are eqs. 2 and 3 taken over the query's points (each registered
query point against its nearest model point), ``norm(d_err) = min(d_err / (D_SCALE·v), 1)`` and
``norm(c_err) = min(c_err / C_SCALE, 1)``: fixed scales, so a score means the same whatever the
candidate set. The lowest ``s_err`` wins; ``score = 1 − s_err`` and below ``min_score`` the
answer is ``"unknown"``. The winning model's grasps are returned in the query cloud's frame,
best success rate first.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .builder import ObjectModel
from .cloud import Cloud, validate
from .descriptor import Descriptor, describe, descriptor_distance
from .grasps import Grasp, rank_grasps
from .metrics import DELTA_FACTOR
from .preprocess import DEFAULT_VOXEL, Prepared, prepare
from .registration import register

log = logging.getLogger(__name__)

UNKNOWN = "unknown"
D_SCALE = 5.0  # norm(d_err) reaches 1 at 5 v
C_SCALE = 0.3  # norm(c_err) reaches 1 at an RGB distance of 0.3
DEFAULT_MIN_SCORE = 0.35
DEFAULT_SHORTLIST = 5
DEFAULT_RANSAC_ITERATIONS = 5000


@dataclass
class IndexedModel:
    model: ObjectModel
    prepared: Prepared
    tree: cKDTree
    descriptors: list[Descriptor]


@dataclass
class ModelIndex:
    """Models prepared for recognition (downsampled, features, k-d trees, descriptors)."""

    models: list[IndexedModel]
    voxel: float

    @property
    def labels(self) -> list[str]:
        return sorted({m.model.label for m in self.models})


def build_index(models: list[ObjectModel], voxel: float | None = None) -> ModelIndex:
    """Prepare ``models`` for :func:`recognize` (done once, when models are loaded)."""
    out = []
    v = voxel or (models[0].voxel if models else DEFAULT_VOXEL)
    for m in models:
        prep = prepare(m.cloud, v, outliers=False)
        descs = [d.descriptor for d in m.views if d.descriptor is not None] or [describe(prep.cloud)]
        out.append(IndexedModel(m, prep, cKDTree(prep.cloud.points), descs))
    return ModelIndex(out, v)


@dataclass
class Candidate:
    label: str
    model_id: str
    s_err: float
    d_err: float
    c_err: float
    overlap: float
    shortlist_distance: float
    transformation: np.ndarray  # query frame -> model frame

    def to_dict(self) -> dict:
        return {"label": self.label, "model_id": self.model_id, "s_err": self.s_err, "score": 1.0 - self.s_err,
                "d_err": self.d_err, "c_err": self.c_err, "overlap": self.overlap,
                "shortlist_distance": self.shortlist_distance}


@dataclass
class Recognition:
    label: str
    model_id: str | None
    score: float
    candidates: list[Candidate]
    grasps: list[Grasp]
    transformation: np.ndarray | None  # model frame -> query frame
    seconds: float
    meta: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"label": self.label, "model_id": self.model_id, "score": self.score,
                "candidates": [c.to_dict() for c in self.candidates],
                "grasps": [g.to_dict() for g in self.grasps],
                "model_to_query": None if self.transformation is None else self.transformation.tolist(),
                "ms": 1000 * self.seconds, **self.meta}


def s_err(d_err: float, c_err: float, voxel: float, alpha: float = 0.5) -> float:
    """Eq. 8 with the fixed normalisations of this module."""
    nd = min(d_err / (D_SCALE * voxel), 1.0)
    nc = min(c_err / C_SCALE, 1.0) if np.isfinite(c_err) else 1.0
    return float(alpha * nd + (1.0 - alpha) * nc)


def shortlist(query: Descriptor, index: ModelIndex, k: int) -> list[tuple[float, IndexedModel]]:
    """The ``k`` models nearest to ``query`` by global descriptor (all if ``k`` ≤ 0)."""
    ranked = sorted(((min(descriptor_distance(query, d) for d in m.descriptors), m) for m in index.models),
                    key=lambda t: t[0])
    return ranked if k <= 0 else ranked[:k]


def score_candidate(query: Prepared, im: IndexedModel, alpha: float, seed: int = 0,
                    method: str = "ransac", ransac_iterations: int = DEFAULT_RANSAC_ITERATIONS) -> Candidate:
    """Register the query onto one model and score it by eq. 8."""
    v = query.voxel
    r = register(query, im.prepared, method=method, seed=seed, max_iterations=ransac_iterations)
    q = query.cloud.transformed(r.transformation)
    dist, idx = im.tree.query(q.points, k=1)
    d_err = float(dist.mean())
    close = dist < DELTA_FACTOR * v
    if q.colors is not None and im.prepared.cloud.colors is not None and close.any():
        c_err = float(np.linalg.norm(q.colors[close] - im.prepared.cloud.colors[idx[close]], axis=1).mean())
    else:
        c_err = float("nan")
    return Candidate(im.model.label, im.model.model_id, s_err(d_err, c_err, v, alpha), d_err, c_err,
                     float(close.mean()), float("nan"), r.transformation)


def recognize(cloud: Cloud, index: ModelIndex, *, alpha: float = 0.5, shortlist_size: int = DEFAULT_SHORTLIST,
              min_score: float = DEFAULT_MIN_SCORE, viewpoint: np.ndarray | None = None, seed: int = 0,
              method: str = "ransac", validated: bool = False,
              ransac_iterations: int = DEFAULT_RANSAC_ITERATIONS) -> Recognition:
    """Recognise one segmented cloud; ``shortlist_size`` ≤ 0 registers against every model."""
    t0 = time.perf_counter()
    if not validated:
        cloud = validate(cloud, name="query")
    if not index.models:
        return Recognition(UNKNOWN, None, 0.0, [], [], None, time.perf_counter() - t0, {"reason": "no models"})
    q = prepare(cloud, index.voxel, viewpoint=viewpoint)
    short = shortlist(describe(q.cloud), index, shortlist_size)
    cands = []
    for dist, im in short:
        c = score_candidate(q, im, alpha, seed, method, ransac_iterations)
        c.shortlist_distance = float(dist)
        cands.append(c)
    cands.sort(key=lambda c: c.s_err)
    best = cands[0]
    score = 1.0 - best.s_err
    label = best.label if score >= min_score else UNKNOWN
    model = next(m.model for m in index.models if m.model.model_id == best.model_id)
    to_query = np.linalg.inv(best.transformation)
    grasps = rank_grasps([g.transformed(to_query) for g in model.grasps]) if label != UNKNOWN else []
    return Recognition(label, best.model_id if label != UNKNOWN else None, float(score), cands, grasps,
                       to_query, time.perf_counter() - t0, {"best_label": best.label})
