"""Algorithm 1 of Kent et al.: object models from a graph of accepted pairwise merges.

Per object label, every view (and every existing model of that label, so new data merges into
existing models) is a node. An edge joins two nodes when the merge classifier accepts the
registration of the smaller onto the larger. Edges are then collapsed one at a time: the two
nodes are merged into one (the target moved by its registration and the union downsampled to the
voxel size), every edge touching either is dropped, and the merged node is tested against the
remaining nodes for new edges, until no edge is left. Each remaining node is a model.

Every model keeps, for each source view, the 4×4 transform from that view's frame into the model
frame, and carries the views' grasps through those transforms.

A view that knows which way is up (``ViewItem.up``: +z for a grasp record's cloud, which is in the
robot base frame) is registered *upright* onto another such node: a turn about the vertical and a
translation (:func:`worker.perception.registration.register_upright`). Merges then keep the up
direction, so a model's views all share one rest pose and a model keeps its ``up`` in
``meta["up"]``. A pair where either side has no up direction is registered in six degrees of freedom.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from .classifier import MergeClassifier
from .cloud import Cloud, concatenate, validate
from .descriptor import Descriptor, describe, descriptor_distance
from .errors import CloudError
from .grasps import Grasp
from .metrics import DELTA_FACTOR, METRIC_NAMES, MergeMetrics, extra_features, merge_metrics
from .preprocess import DEFAULT_VOXEL, Prepared, prepare, voxel_downsample
from .registration import RANSAC_MAX_ITERATIONS, Registration, register, register_upright

log = logging.getLogger(__name__)

#: The largest number of points a model keeps (after voxel downsampling); larger unions are
#: downsampled further, in steps of 1.25 v.
MAX_MODEL_POINTS = 6000


@dataclass(frozen=True)
class ViewItem:
    """One input view: a segmented cloud, its label and the grasps recorded on it (in its frame)."""

    cloud: Cloud
    label: str
    grasps: tuple[Grasp, ...] = ()
    view_id: str = ""
    viewpoint: np.ndarray | None = None
    #: The up direction (against gravity) in the view's frame, if known.
    up: np.ndarray | None = None


@dataclass
class ModelView:
    """A source view of a model: its id, view-frame → model-frame transform and descriptor."""

    view_id: str
    transform: np.ndarray
    descriptor: Descriptor | None = None


@dataclass
class ObjectModel:
    """A merged model of one object: cloud in the model frame, source views and grasps."""

    model_id: str
    label: str
    cloud: Cloud
    views: list[ModelView]
    grasps: list[Grasp]
    voxel: float
    meta: dict = field(default_factory=dict)

    @property
    def view_ids(self) -> list[str]:
        return [v.view_id for v in self.views]


@dataclass
class PairDecision:
    """A tested candidate merge of ``target`` onto ``base``."""

    base: int
    target: int
    registration: Registration
    metrics: MergeMetrics
    p_success: float
    accepted: bool
    accept_threshold: float = 0.5
    #: the decision's record in the build's ``decisions`` (when they are kept), marked when merged
    record: dict | None = None


@dataclass
class BuildConfig:
    voxel: float = DEFAULT_VOXEL
    delta_factor: float = DELTA_FACTOR
    method: str = "ransac"
    seed: int = 0
    order: str = "best"  # "best": highest-probability edge first; "random": as the paper
    merge: bool = True  # False: the plain baseline, every view its own model
    ransac_iterations: int = 10_000  # pair tests are many and mostly rejected: half the default budget
    #: Pairs whose global descriptors differ by more than this are rejected without registering
    #: them (None: test every pair, as the paper). Chosen on the tuning objects' pair tests.
    prefilter: float | None = None
    #: Register nodes that both know their up direction by yaw and translation only (False: always
    #: in six degrees of freedom, as the paper).
    upright: bool = True
    #: Compute the extra inputs (``metrics.extra``) for every pair test, whichever classifier decides
    #: (they are computed anyway when the classifier uses them); decisions then record them.
    extended_features: bool = False


@dataclass
class BuildReport:
    models: list[ObjectModel]
    skipped: list[tuple[str, str]]
    pairs_tested: int
    merges: int
    seconds: float
    decisions: list[dict] = field(default_factory=list)


@dataclass
class _Node:
    cloud: Cloud
    prepared: Prepared
    views: list[ModelView]
    grasps: list[Grasp]
    model_id: str | None = None
    meta: dict = field(default_factory=dict)
    up: np.ndarray | None = None


def _prepared_view(item: ViewItem, voxel: float) -> Prepared:
    return prepare(item.cloud, voxel, viewpoint=item.viewpoint)


def _cap(cloud: Cloud, voxel: float) -> Cloud:
    v = voxel
    while len(cloud) > MAX_MODEL_POINTS:
        v *= 1.25
        cloud = voxel_downsample(cloud, v)
    return cloud


def evaluate_pair(target: Prepared, base: Prepared, classifier: MergeClassifier | None, delta: float,
                  method: str = "ransac", seed: int = 0, max_iterations: int = RANSAC_MAX_ITERATIONS,
                  ups: tuple[np.ndarray, np.ndarray] | None = None,
                  extended: bool = False) -> tuple[Registration, MergeMetrics, float]:
    """Register ``target`` onto ``base``, compute eqs. 1–7 and the classifier's P(success).

    The extra inputs (``metrics.extra``, :data:`~worker.perception.metrics.EXTRA_NAMES`) are computed
    when ``extended`` or when the classifier uses them.

    With ``ups`` (the up directions of target and base, each in its own frame) the registration is
    upright (yaw and translation only); otherwise ``method`` in six degrees of freedom.

    The paper leaves open which of the two clouds is B in eqs. 1–7. Here B is the smaller one
    (with both in ``base``'s frame after the registration): the metrics then ask how much of the
    smaller cloud the larger one explains, which separates good merges from bad ones much better
    than the reverse (cross-validated on the tuning pairs at ≤ 3% false positives: 84% accuracy
    against 76% with B the larger cloud).
    """
    if ups is not None:
        r = register_upright(target, base, ups[0], ups[1], seed=seed)
    else:
        r = register(target, base, method=method, seed=seed, max_iterations=max_iterations)
    moved = target.cloud.transformed(r.transformation)
    smaller, larger = (moved, base.cloud) if len(target.cloud) <= len(base.cloud) else (base.cloud, moved)
    m = merge_metrics(smaller, larger, delta)
    if extended or (classifier is not None and classifier.features != METRIC_NAMES):
        m = extra_features(m, base.cloud, moved, r.fitness, r.inlier_rmse, base.voxel)
    p = float(classifier.probability(m)[0]) if classifier is not None else float("nan")
    return r, m, p


def _descriptor_gap(x: _Node, y: _Node) -> float:
    return min(descriptor_distance(p.descriptor, q.descriptor) for p in x.views for q in y.views
               if p.descriptor is not None and q.descriptor is not None)


def _ups(target: _Node, base: _Node) -> tuple[np.ndarray, np.ndarray] | None:
    return (target.up, base.up) if target.up is not None and base.up is not None else None


@dataclass(frozen=True)
class Deciders:
    """The merge classifiers of a build: one for upright registrations, one for free (6-DoF) ones."""

    upright: MergeClassifier
    free: MergeClassifier

    @classmethod
    def of(cls, classifier: MergeClassifier | None, free_classifier: MergeClassifier | None = None) -> Deciders:
        """``classifier`` for upright pairs (default: the shipped upright tree on the paper's seven
        metrics; :func:`~worker.perception.classifier.load_extended_default` is the strict extended
        option) and ``free_classifier`` for free ones (default: ``classifier`` if one was given, else
        the shipped free tree)."""
        from .classifier import load_default, load_free_default
        if classifier is None:
            return cls(load_default(), free_classifier or load_free_default())
        return cls(classifier, free_classifier or classifier)


def _test(nodes: dict[int, _Node], a: int, b: int, deciders: Deciders, cfg: BuildConfig) -> PairDecision | None:
    if cfg.prefilter is not None and _descriptor_gap(nodes[a], nodes[b]) > cfg.prefilter:
        return None
    # the smaller node is registered onto the larger (the larger has more to match against)
    base, target = (a, b) if len(nodes[a].prepared) >= len(nodes[b].prepared) else (b, a)
    ups = _ups(nodes[target], nodes[base]) if cfg.upright else None
    classifier = deciders.upright if ups is not None else deciders.free
    r, m, p = evaluate_pair(nodes[target].prepared, nodes[base].prepared, classifier,
                            cfg.delta_factor * cfg.voxel, cfg.method, cfg.seed, cfg.ransac_iterations, ups,
                            cfg.extended_features)
    return PairDecision(base, target, r, m, p, p >= classifier.accept_threshold, classifier.accept_threshold)


def _merge(b: _Node, t: _Node, reg: Registration, voxel: float) -> _Node:
    tr = reg.transformation
    union = concatenate([b.cloud, t.cloud.transformed(tr)])
    merged = _cap(voxel_downsample(union, voxel), voxel)
    views = b.views + [ModelView(v.view_id, tr @ v.transform, v.descriptor) for v in t.views]
    grasps = b.grasps + [g.transformed(tr) for g in t.grasps]
    up = b.up if b.up is not None else (tr[:3, :3] @ t.up if t.up is not None else None)
    return _Node(merged, prepare(merged, voxel, outliers=False), views, grasps, b.model_id or t.model_id,
                 _meta_with_up(b.meta, up), up)


def _meta_with_up(meta: dict, up: np.ndarray | None) -> dict:
    out = {k: v for k, v in meta.items() if k != "up"}
    if up is not None:
        out["up"] = [float(x) for x in up]
    return out


def _view_record(view: ModelView) -> dict:
    return {"view_id": view.view_id, "transform": np.asarray(view.transform).tolist()}


def graph_merge(nodes: list[_Node], deciders: Deciders, cfg: BuildConfig,
                decisions: list[dict] | None = None, progress: Callable[[int], None] | None = None) -> tuple[list[_Node], int, int]:
    """Algorithm 1 on ``nodes``; returns the final nodes, pairs tested and merges made.

    ``progress`` is called with 1 after each pair test (or prefiltered pair).
    """
    rng = np.random.default_rng(cfg.seed)
    live: dict[int, _Node] = dict(enumerate(nodes))
    next_id = len(nodes)
    edges: list[PairDecision] = []
    tested = 0

    def record(d: PairDecision) -> None:
        # enough to rebuild the candidate merge for a researcher to judge: each node's views with their
        # view -> node transforms, and the registration of the target node onto the base node
        if decisions is not None:
            base, target = live[d.base], live[d.target]
            d.record = {"base": base.views[0].view_id, "target": target.views[0].view_id,
                        "base_views": [_view_record(v) for v in base.views],
                        "target_views": [_view_record(v) for v in target.views],
                        "transformation": np.asarray(d.registration.transformation).tolist(),
                        "registration": d.registration.method,
                        "metrics": d.metrics.to_dict(), "p_success": d.p_success, "accepted": d.accepted,
                        "accept_threshold": d.accept_threshold,
                        "fitness": d.registration.fitness, "descriptor_gap": _descriptor_gap(base, target),
                        "merged": False}
            decisions.append(d.record)

    def consider(a: int, b: int) -> None:
        """Test the pair (a, b) and keep it as an edge if the classifier accepts the merge."""
        nonlocal tested
        d = _test(live, a, b, deciders, cfg)
        if progress:
            progress(1)
        if d is None:
            return
        tested += 1
        record(d)
        if d.accepted:
            edges.append(d)

    keys = list(live)
    for i, a in enumerate(keys):  # lines 4-8
        for b in keys[i + 1:]:
            consider(a, b)
    merges = 0
    while edges:  # lines 9-20
        if cfg.order == "random":
            e = edges.pop(int(rng.integers(len(edges))))
        else:
            edges.sort(key=lambda d: (d.p_success, -d.metrics.d_err))
            e = edges.pop()
        if e.record is not None:  # an accepted edge can be dropped unmerged when a neighbour merges first
            e.record["merged"] = True
        merged = _merge(live[e.base], live[e.target], e.registration, cfg.voxel)
        del live[e.base], live[e.target]
        edges = [d for d in edges if d.base not in (e.base, e.target) and d.target not in (e.base, e.target)]
        nid = next_id
        next_id += 1
        live[nid] = merged
        merges += 1
        for other in list(live):
            if other != nid:
                consider(nid, other)
    return list(live.values()), tested, merges


def _node_from_model(m: ObjectModel) -> _Node:
    up = np.asarray(m.meta["up"], dtype=np.float64) if m.meta.get("up") is not None else None
    return _Node(m.cloud, prepare(m.cloud, m.voxel, outliers=False), list(m.views), list(m.grasps), m.model_id,
                 dict(m.meta), up)


def _unit(up: np.ndarray, name: str) -> np.ndarray:
    u = np.asarray(up, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(u)) if u.shape == (3,) else 0.0
    if not np.isfinite(norm) or norm < 1e-9:
        raise CloudError(f"{name}: the up direction must be a non-zero 3-vector, got {np.asarray(up).tolist()}", "bad_up")
    return u / norm


def build_models(items: Iterable[ViewItem], classifier: MergeClassifier | None = None,
                 config: BuildConfig | None = None, existing: Iterable[ObjectModel] = (),
                 progress: Callable[[int], None] | None = None, keep_decisions: bool = False,
                 free_classifier: MergeClassifier | None = None) -> BuildReport:
    """Build object models per label from ``items`` (merging into ``existing`` models of the same label).

    ``classifier`` decides upright pairs and ``free_classifier`` six-degree-of-freedom ones
    (see :meth:`Deciders.of` for the defaults).

    Views that fail validation are skipped and listed in ``report.skipped`` as ``(view_id, reason)``;
    the other views still build. ``progress`` is called with the running total of pair tests done
    (all pairs of a label first, ``n(n−1)/2``, then the re-tests after each merge).
    """
    cfg = config or BuildConfig()
    deciders = Deciders.of(classifier, free_classifier) if cfg.merge else None
    t0 = time.perf_counter()
    skipped: list[tuple[str, str]] = []
    by_label: dict[str, list[_Node]] = {}
    for k, item in enumerate(items):
        vid = item.view_id or f"view{k}"
        try:
            cloud = validate(item.cloud, name=vid)
            up = _unit(item.up, vid) if item.up is not None else None
            prep = prepare(cloud, cfg.voxel, viewpoint=item.viewpoint)
            if len(prep) < 10:
                raise CloudError(f"{vid}: only {len(prep)} points after downsampling to {cfg.voxel} m", "too_few")
        except CloudError as exc:
            log.warning("skipping view %s: %s", vid, exc)
            skipped.append((vid, str(exc)))
            continue
        desc = describe(prep.cloud)
        node = _Node(prep.cloud, prep, [ModelView(vid, np.eye(4), desc)],
                     [Grasp(g.pose, g.attempts, g.successes, g.grasp_id, g.source_view or vid, g.meta) for g in item.grasps],
                     meta=_meta_with_up({}, up), up=up)
        by_label.setdefault(item.label, []).append(node)
    for m in existing:
        by_label.setdefault(m.label, []).insert(0, _node_from_model(m))
    models: list[ObjectModel] = []
    decisions: list[dict] | None = [] if keep_decisions else None
    done = 0

    def tick(k: int) -> None:  # graph_merge counts increments; callers get the running total
        nonlocal done
        done += k
        if progress:
            progress(done)

    tested = merges = 0
    for label in sorted(by_label):
        nodes = by_label[label]
        if cfg.merge and len(nodes) > 1:
            first = len(decisions) if decisions is not None else 0
            nodes, t, mg = graph_merge(nodes, deciders, cfg, decisions, tick)  # type: ignore[arg-type]
            if decisions is not None:
                for d in decisions[first:]:
                    d["label"] = label
            tested += t
            merges += mg
        for i, n in enumerate(nodes):
            mid = n.model_id or f"{label}#{i}:{n.views[0].view_id}"
            models.append(ObjectModel(mid, label, n.cloud, n.views, n.grasps, cfg.voxel, n.meta))
    dt = time.perf_counter() - t0
    log.info("built %d models from %d labels in %.1f s (%d pair tests, %d merges, %d views skipped)",
             len(models), len(by_label), dt, tested, merges, len(skipped))
    return BuildReport(models, skipped, tested, merges, dt, decisions or [])


def candidate_merge(base: Cloud, target: Cloud, voxel: float = DEFAULT_VOXEL,
                    classifier: MergeClassifier | None = None, seed: int = 0,
                    ups: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Register ``target`` onto ``base`` and describe the candidate merge for a researcher to judge.

    With ``ups`` (target's and base's up directions) the registration is upright and the default
    classifier the upright one; otherwise six degrees of freedom and the free classifier.

    Returns the transformation (target frame → base frame), fitness, inlier RMSE, the seven
    metrics, the classifier's P(success) and verdict. The metrics row is what
    :func:`worker.perception.classifier.retrain` takes with the researcher's verdict.
    """
    if classifier is None:
        from .classifier import load_default, load_free_default
        classifier = load_default() if ups is not None else load_free_default()
    b = prepare(validate(base, name="base"), voxel)
    t = prepare(validate(target, name="target"), voxel)
    r, m, p = evaluate_pair(t, b, classifier, DELTA_FACTOR * voxel, seed=seed, ups=ups)
    return {"transformation": r.transformation.tolist(), "fitness": r.fitness, "inlier_rmse": r.inlier_rmse,
            "metrics": m.to_dict(), "p_success": p, "accepted": p >= classifier.accept_threshold}
