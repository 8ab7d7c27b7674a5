"""Recognition of a segmented cloud against object models.

For a query cloud Q the recogniser (1) ranks the models by the global descriptor of
:mod:`.descriptor` (the distance to a model is the smallest distance to any of its source views)
and keeps a shortlist: the models whose descriptor distance is within ``margin`` of the nearest,
at most ``shortlist`` of them; (2) registers Q onto each shortlisted model with the
model-building pipeline; (3) scores each registration by

    s_err = α · norm(d_err) + (1 − α) · norm(c_err)                      (paper, eq. 8)

where ``d_err`` and ``c_err`` are eqs. 2 and 3 taken over the query's points (each registered
query point against its nearest model point), ``norm(d_err) = min(d_err / (D_SCALE·v), 1)`` and
``norm(c_err) = min(c_err / C_SCALE, 1)``: fixed scales, so a score means the same whatever the
candidate set. The lowest ``s_err`` wins, ``score = 1 − s_err``. The winning model's grasps are
returned in the query cloud's frame, best success rate first.

**"unknown"**: a query whose descriptor is farther than ``max_distance`` from every source view of
every model resembles nothing in the database and is answered "unknown" without registering it;
so is a winner scoring below ``min_score`` (after a retry: see :func:`recognize`). Measured with
models of five objects and queries from held-out views of them and from five strangers (two
random half splits; ``make bench`` prints the same on untuned objects and on real data), on the
tuning objects: the descriptor bar at 0.5 kept 98% of the known queries right and answered
"unknown" to 77% of the strangers, while a score bar at 0.25 cost 4% of the known queries and
caught only 15% of the strangers — at Kinect noise a wrong model registers almost as well as the
right one. So the first bar is the descriptor distance, and ``min_score`` is off (0).

A query that passes it and is registered is then answered "unknown" when its
:func:`stranger_evidence` is over ``DEFAULT_STRANGER_BAR``: the descriptor distance to the winner
divided by the winner's own view-to-view spread (measured on the database, so it adapts to real
views, whose spread is larger than rendered ones'), against the registration score. Neither
witness alone separates the look-alike boxes of real data; together, calibrated on the tuning
objects only (at most 1% of their known queries lost), they do (docs/perception.md, "Open set on
real data").

Why the shortlist is narrow: on the tuning objects (rendered Kinect views at ~1.3 m, depth noise
≈ 3 mm), choosing by ``s_err`` among the ten descriptor-nearest models was right 92–93% of the
time, the descriptor's nearest model 96–97%, and ``s_err`` among the models within 0.02 of the
nearest 96–97.5%. So the descriptor decides clear cases, ``s_err`` decides near-ties, and the
registration gives the pose (for the grasps) and the confidence. ``margin=float("inf")`` with
``shortlist_size=0`` is the paper's exhaustive rule.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .builder import ObjectModel
from .cloud import Cloud, validate
from .descriptor import Descriptor, DescriptorTable, describe
from .grasps import Grasp, rank_grasps
from .metrics import DELTA_FACTOR
from .preprocess import DEFAULT_VOXEL, Prepared, adaptive_voxel, prepare, remove_outliers, voxel_downsample
from .registration import register

log = logging.getLogger(__name__)

UNKNOWN = "unknown"
D_SCALE = 5.0  # norm(d_err) reaches 1 at 5 v
C_SCALE = 0.3  # norm(c_err) reaches 1 at an RGB distance of 0.3
DEFAULT_MIN_SCORE = 0.0
#: Farther than this (descriptor distance) from every model's source views: "unknown".
DEFAULT_MAX_DISTANCE = 0.5
#: A winner scoring below this is more often a failed registration than a stranger: retry it.
RETRY_BELOW_SCORE = 0.25
DEFAULT_SHORTLIST = 3
DEFAULT_MARGIN = 0.02
#: Models (and, against them, queries) are registered at the voxel ``v_m = v · 1.25^k`` that
#: leaves at most this many model points (``norm(d_err)`` then uses ``v_m``); descriptors stay at ``v``.
MAX_REGISTRATION_POINTS = 1500
DEFAULT_RANSAC_ITERATIONS = 10000  # 97.0% vs 96.5% at 20 000 on the tuning objects, half the time
#: The open-set rule after registration (:func:`stranger_evidence`): "unknown" above the bar.
#: Weight and bar calibrated on the tuning objects only (worker.datasets.TUNING_OBJECTS; see
#: docs/perception.md, "Open set on real data").
DEFAULT_STRANGER_WEIGHT = 1.0
DEFAULT_STRANGER_BAR = 0.47
#: A label's view spread when the index has no label with two views (the tuning objects' median).
DEFAULT_SPREAD = 0.17
#: Spreads are floored here: two near-identical views must not make every new view a stranger.
MIN_SPREAD = 0.02


@dataclass
class IndexedModel:
    model: ObjectModel
    prepared: Prepared
    tree: cKDTree
    descriptors: list[Descriptor]


@dataclass
class ModelIndex:
    """Models prepared for recognition (downsampled, features, k-d trees, descriptors).

    The descriptors of all models' source views are stacked in one :class:`DescriptorTable`,
    so ranking the models for a query is a few matrix–vector products whatever their number;
    only the shortlist is registered, so a query's cost grows far less than linearly with the models.
    """

    models: list[IndexedModel]
    voxel: float
    table: DescriptorTable = field(init=False, repr=False)
    by_id: dict[str, IndexedModel] = field(init=False, repr=False)
    #: per label, how far its own source views lie from each other (see :func:`view_spread`)
    spread: dict[str, float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.table = DescriptorTable([m.descriptors for m in self.models])
        self.by_id = {m.model.model_id: m for m in self.models}
        by_label: dict[str, list[Descriptor]] = {}
        for m in self.models:
            by_label.setdefault(m.model.label, []).extend(m.descriptors)
        own = {label: view_spread(ds) for label, ds in by_label.items()}
        measured = [v for v in own.values() if v is not None]
        # a label with one view has no spread of its own: the index's typical one stands in
        typical = float(np.median(measured)) if measured else DEFAULT_SPREAD
        self.spread = {label: typical if v is None else max(v, MIN_SPREAD) for label, v in own.items()}

    @property
    def labels(self) -> list[str]:
        return sorted({m.model.label for m in self.models})


def view_spread(descriptors: list[Descriptor]) -> float | None:
    """The median, over an object's source views, of the descriptor distance to its nearest other view.

    How far a new view of the object may be expected to lie from its nearest known one, measured
    on the database itself: in the same sensor's noise, lighting and segmentation as the queries,
    which is why the open-set rule divides by it rather than using one fixed distance
    (real views spread twice as far as rendered ones). None for fewer than two views.
    """
    if len(descriptors) < 2:
        return None
    table = DescriptorTable([[d] for d in descriptors])
    nearest = []
    for i, d in enumerate(descriptors):
        dist = table.row_distances(d)
        dist[i] = np.inf
        nearest.append(float(dist.min()))
    return float(np.median(nearest))


def stranger_evidence(distance: float, spread: float, score: float, weight: float = DEFAULT_STRANGER_WEIGHT) -> float:
    """How much a recognised query looks like an object outside the database (higher: more).

    ``log(distance / spread) − weight · score``: the descriptor distance to the winning object's
    nearest source view in units of that object's own view-to-view spread, against how well the
    query registered onto the winner (``score = 1 − s_err``, eq. 8). Two independent witnesses:
    a stranger that resembles a known object in colour and shape distribution (the descriptor) still
    fits its surface and colours worse after registration, and a known view far from its
    siblings (a face seen once) still registers well.
    """
    return float(np.log(max(distance, 1e-6) / spread) - weight * score)


def build_index(models: list[ObjectModel], voxel: float | None = None) -> ModelIndex:
    """Prepare ``models`` for :func:`recognize` (done once, when models are loaded)."""
    out = []
    v = voxel or (models[0].voxel if models else DEFAULT_VOXEL)
    for m in models:
        vm = adaptive_voxel(m.cloud, v, MAX_REGISTRATION_POINTS)
        prep = prepare(m.cloud, vm, outliers=False)
        descs = [d.descriptor for d in m.views if d.descriptor is not None] or [describe(prepare(m.cloud, v).cloud)]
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


def shortlist(query: Descriptor, index: ModelIndex, k: int, margin: float = float("inf")) -> list[tuple[float, IndexedModel]]:
    """Models by descriptor distance: those within ``margin`` of the nearest, at most ``k`` (all if ``k`` ≤ 0)."""
    dist = index.table.distances(query)
    if dist.size == 0:
        return []
    within = np.flatnonzero(dist <= dist.min() + margin)
    if 0 < k < within.size:  # the k nearest of them, without sorting every model
        within = within[np.argpartition(dist[within], k - 1)[:k]]
    order = within[np.argsort(dist[within], kind="stable")]
    return [(float(dist[i]), index.models[i]) for i in order]


def score_candidate(query: Prepared, im: IndexedModel, alpha: float, seed: int = 0,
                    method: str = "ransac", ransac_iterations: int = DEFAULT_RANSAC_ITERATIONS,
                    norm_voxel: float | None = None) -> Candidate:
    """Register the query (prepared at the model's voxel) onto one model and score it by eq. 8."""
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
    return Candidate(im.model.label, im.model.model_id, s_err(d_err, c_err, norm_voxel or v, alpha), d_err, c_err,
                     float(close.mean()), float("nan"), r.transformation)


def best_per_model(cands: list[Candidate]) -> list[Candidate]:
    """One candidate per model, its best registration, lowest ``s_err`` first: the retry registers the
    nearest model again, and that second try replaces the first rather than listing the model twice."""
    best: dict[str, Candidate] = {}
    for c in cands:
        if c.model_id not in best or c.s_err < best[c.model_id].s_err:
            best[c.model_id] = c
    return sorted(best.values(), key=lambda c: c.s_err)


def recognize(cloud: Cloud, index: ModelIndex, *, alpha: float = 0.5, shortlist_size: int = DEFAULT_SHORTLIST,
              margin: float = DEFAULT_MARGIN,
              min_score: float = DEFAULT_MIN_SCORE, max_distance: float | None = DEFAULT_MAX_DISTANCE,
              viewpoint: np.ndarray | None = None, seed: int = 0,
              method: str = "ransac", validated: bool = False,
              ransac_iterations: int = DEFAULT_RANSAC_ITERATIONS, fallback: int = 2,
              stranger_bar: float | None = DEFAULT_STRANGER_BAR,
              stranger_weight: float = DEFAULT_STRANGER_WEIGHT) -> Recognition:
    """Recognise one segmented cloud.

    ``shortlist_size`` ≤ 0 with ``margin=inf`` registers against every model (brute force).
    ``max_distance=None`` turns the open set off (closed set: always the best model); otherwise a
    query is "unknown" when its descriptor is farther than ``max_distance`` from every model
    (before any registration), or when the winner's :func:`stranger_evidence` is over
    ``stranger_bar`` (None: that rule off). ``meta`` carries the evidence either way.
    When the best score is below ``RETRY_BELOW_SCORE`` (or ``min_score``), the nearest model is
    registered again with another RANSAC seed and ``fallback`` more models are tried.
    """
    t0 = time.perf_counter()
    if not validated:
        cloud = validate(cloud, name="query")
    if not index.models:
        return Recognition(UNKNOWN, None, 0.0, [], [], None, time.perf_counter() - t0, {"reason": "no models"})
    small = remove_outliers(voxel_downsample(Cloud(cloud.points, cloud.colors), index.voxel))
    desc = describe(small)
    short = shortlist(desc, index, shortlist_size, margin)
    if max_distance is not None and short[0][0] > max_distance:
        nearest = short[0][1].model
        return Recognition(UNKNOWN, None, 0.0, [], [], None, time.perf_counter() - t0,
                           {"best_label": nearest.label, "reason": f"resembles no model: descriptor distance "
                            f"{short[0][0]:.3f} to the nearest ({nearest.label}) is over {max_distance:g}"})
    cands = []
    at_voxel: dict[float, Prepared] = {}

    def score(dist: float, im: IndexedModel, s: int) -> None:
        vm = im.prepared.voxel
        if vm not in at_voxel:
            at_voxel[vm] = prepare(cloud, vm, viewpoint=viewpoint)
        c = score_candidate(at_voxel[vm], im, alpha, s, method, ransac_iterations)
        c.shortlist_distance = float(dist)
        cands.append(c)

    for dist, im in short:
        score(dist, im, seed)
    cands.sort(key=lambda c: c.s_err)
    if 1.0 - cands[0].s_err < max(min_score, RETRY_BELOW_SCORE) and fallback > 0:
        # a low score is often a failed registration rather than a stranger: retry the nearest
        # models with a fresh RANSAC seed before answering "unknown"
        tried = {c.model_id for c in cands}
        more = [t for t in shortlist(desc, index, len(tried) + fallback) if t[1].model.model_id not in tried]
        for dist, im in [short[0]] + more[:fallback]:
            score(dist, im, seed + 1)
        cands = best_per_model(cands)
    best = cands[0]
    best_score = 1.0 - best.s_err
    label = best.label if best_score >= min_score else UNKNOWN
    distance = min(c.shortlist_distance for c in cands if c.label == best.label)
    spread = index.spread.get(best.label, DEFAULT_SPREAD)
    evidence = stranger_evidence(distance, spread, best_score, stranger_weight)
    meta: dict = {"best_label": best.label, "descriptor_distance": distance, "view_spread": spread,
                  "stranger_evidence": evidence}
    if max_distance is not None and stranger_bar is not None and evidence > stranger_bar and label != UNKNOWN:
        label = UNKNOWN
        meta["reason"] = (f"unlike {best.label}: descriptor distance {distance:.3f} is {distance / spread:.1f}× its "
                          f"views' spread and the registration scores {best_score:.2f} (evidence {evidence:.2f} "
                          f"over {stranger_bar:g})")
    model = index.by_id[best.model_id].model
    to_query = np.linalg.inv(best.transformation)
    grasps = rank_grasps([g.transformed(to_query) for g in model.grasps]) if label != UNKNOWN else []
    return Recognition(label, best.model_id if label != UNKNOWN else None, float(best_score), cands, grasps,
                       to_query, time.perf_counter() - t0, meta)


def recognize_scene(scene: Cloud, index: ModelIndex, *, viewpoint: np.ndarray | None = None,
                    max_objects: int = 10, **kwargs: object) -> list[dict]:
    """Segment a whole tabletop scene and recognise each object.

    Returns one dict per segment (largest first): the :meth:`Recognition.to_dict` fields plus
    ``centroid``, ``bbox_min``, ``bbox_max`` and ``points`` of the segment, in the scene's frame.
    """
    from .segmentation import segment_tabletop

    out = []
    for seg in segment_tabletop(scene, viewpoint=viewpoint).segments[:max_objects]:
        r = recognize(seg.cloud, index, viewpoint=viewpoint, **kwargs)  # type: ignore[arg-type]
        out.append({**r.to_dict(), **seg.to_dict()})
    return out
