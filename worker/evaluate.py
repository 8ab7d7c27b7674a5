"""The paper's evaluation protocol: repeated random sub-sampling, per object.

Each iteration splits every object's views at random into a training part (``train_fraction``)
and a test part; models are built from the training views only (Algorithm 1, or the plain
baseline: every training view its own model and brute-force registration against all of them),
and every test view is recognised. An "unknown" answer counts as wrong.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from .perception.builder import BuildConfig, ViewItem, build_models
from .perception.classifier import MergeClassifier
from .perception.cloud import Cloud, validate
from .perception.errors import CloudError
from .perception.recognition import (
    DEFAULT_MARGIN,
    DEFAULT_MAX_DISTANCE,
    DEFAULT_MIN_SCORE,
    DEFAULT_RANSAC_ITERATIONS,
    DEFAULT_SHORTLIST,
    DEFAULT_STRANGER_BAR,
    DEFAULT_STRANGER_WEIGHT,
    UNKNOWN,
    build_index,
    recognize,
    stranger_evidence,
)

log = logging.getLogger(__name__)


@dataclass
class EvalConfig:
    iterations: int = 5
    train_fraction: float = 0.5
    seed: int = 0
    baseline: bool = False  # every training view its own model, no shortlist
    alpha: float = 0.5
    shortlist: int = DEFAULT_SHORTLIST
    margin: float = DEFAULT_MARGIN
    min_score: float = DEFAULT_MIN_SCORE
    # the deployed "unknown" bar: an answer of "unknown" counts as wrong (the baseline has no bar)
    max_distance: float | None = DEFAULT_MAX_DISTANCE
    voxel: float = 0.004
    ransac_iterations: int = DEFAULT_RANSAC_ITERATIONS
    max_queries: int | None = None  # per iteration, a random subset of the test views (for slow baselines)
    stranger_weight: float = DEFAULT_STRANGER_WEIGHT
    stranger_bar: float | None = DEFAULT_STRANGER_BAR  # None: the open set by the descriptor bar alone


def train_count(views: int, fraction: float) -> int:
    """How many of an object's ``views`` train: ``fraction`` of them, rounded, but at least one each
    side when there are two or more (one view can only train)."""
    k = int(round(views * fraction))
    return min(max(k, 1), views - 1) if views > 1 else views


def views_needed(fraction: float) -> int:
    """The fewest views an object needs for :func:`split` to give it a training and a test view
    (2 for every fraction, since the split keeps one each side)."""
    return next(n for n in range(1, 10_000) if 0 < train_count(n, fraction) < n)


def split(labels: list[str], fraction: float, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """Per label, a random ``fraction`` of the indices for training (at least one each side when possible)."""
    train, test = [], []
    by: dict[str, list[int]] = {}
    for i, lab in enumerate(labels):
        by.setdefault(lab, []).append(i)
    for lab in sorted(by):
        idx = list(rng.permutation(by[lab]))
        k = train_count(len(idx), fraction)
        train += idx[:k]
        test += idx[k:]
    return sorted(train), sorted(test)


def plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


@dataclass
class LeftOut:
    """An object the evaluation leaves out: too few usable views for a training and a test view."""

    label: str
    views: int
    needed: int

    def describe(self, unit: str = "view") -> str:
        return f"{self.label} has {plural(self.views, unit)}, needs at least {self.needed}"

    def to_dict(self, unit: str = "view") -> dict:
        return {"object": self.label, "views": self.views, "needed": self.needed, "reason": self.describe(unit)}


class EvaluationRefused(ValueError):
    """Nothing can be evaluated: no object has enough views for a training and a test view.

    An evaluation with no test view has no accuracy; reporting 0% ± 0% would be a guess."""

    def __init__(self, left_out: list[LeftOut], needed: int, unit: str = "view") -> None:
        self.left_out, self.needed, self.unit = left_out, needed, unit
        super().__init__(self.describe())

    def describe(self, unit: str | None = None) -> str:
        unit = unit or self.unit
        why = f"every object needs at least {plural(self.needed, unit)} (one to train on, one to test)"
        if not self.left_out:
            return f"nothing to evaluate: there are no usable labelled {unit}s; {why}"
        return (f"nothing to evaluate: {why}, and none has that many: "
                + "; ".join(o.describe(unit) for o in self.left_out))


def eligible(clean: list[tuple], fraction: float, also_labels: Iterable[str] = (),
             unit: str = "view") -> tuple[list[tuple], list[LeftOut]]:
    """The items of the objects with enough views to split, and the objects left out (``also_labels``:
    objects in scope whose views were all unusable, left out with 0). Raises :class:`EvaluationRefused`
    when no object is left."""
    needed = views_needed(fraction)
    counts = Counter(lab for _, lab, *_ in clean)
    for lab in also_labels:
        counts.setdefault(lab, 0)
    left_out = [LeftOut(lab, n, needed) for lab, n in sorted(counts.items()) if n < needed]
    dropped = {o.label for o in left_out}
    kept = [item for item in clean if item[1] not in dropped]
    if not kept:
        raise EvaluationRefused(left_out, needed, unit)
    for o in left_out:
        log.info("evaluation leaves out %s", o.describe(unit))
    return kept, left_out


#: An evaluation item: ``(view_id, label, cloud)`` or ``(view_id, label, cloud, up)``, ``up`` the
#: view's up direction in its frame (None if unknown; see :class:`worker.perception.builder.ViewItem`).
Item = tuple


def validated(items: list[Item]) -> tuple[list[tuple[str, str, Cloud, np.ndarray | None]], list[dict]]:
    """The items whose clouds pass validation (as 4-tuples), and the others as ``{"view", "reason"}``."""
    clean, skipped = [], []
    for item in items:
        vid, lab, c = item[:3]
        try:
            clean.append((vid, lab, validate(c, name=vid), item[3] if len(item) > 3 else None))
        except CloudError as exc:
            skipped.append({"view": vid, "reason": str(exc)})
    return clean, skipped


def evaluate(items: list[Item], config: EvalConfig | None = None,
             classifier: MergeClassifier | None = None, progress: bool = True,
             truth: dict | None = None, also_labels: Iterable[str] = (), unit: str = "view") -> dict:
    """Run the protocol on ``items`` = ``[(view_id, label, cloud), ...]``; returns the result document.

    With ``truth`` (``{view_id: worker.render.ViewTruth}`` for every item, as a rendered dataset's
    manifest gives) the document adds ``models_per_rest_pose`` (models over the rest poses each
    object's training views cover, mean over objects and iterations) and ``wrong_merge_rate`` (the
    share of the merges made that the renderer's ground truth calls wrong, over all iterations).

    Objects with too few views for a training and a test view are left out (``left_out`` says which,
    with ``also_labels`` for objects whose views were all unusable, in words of ``unit``); with none
    left it raises :class:`EvaluationRefused` rather than report an accuracy over no test view."""
    cfg = config or EvalConfig()
    rng = np.random.default_rng(cfg.seed)
    clean, skipped = validated(items)
    clean, left_out = eligible(clean, cfg.train_fraction, also_labels, unit)
    labels_all = sorted({lab for _, lab, *_ in clean})
    pos = {lab: i for i, lab in enumerate(labels_all + [UNKNOWN])}
    confusion = np.zeros((len(labels_all), len(labels_all) + 1), dtype=int)
    iterations, build_s, latencies, models_per_object, queries = [], [], [], [], []
    judged: list[dict] = []
    bar_total = cfg.iterations
    outer = tqdm(range(cfg.iterations), desc="evaluate", unit="iter", disable=not progress, total=bar_total)
    for it in outer:
        train, test = split([lab for _, lab, *_ in clean], cfg.train_fraction, rng)
        if cfg.max_queries is not None and len(test) > cfg.max_queries:
            test = sorted(rng.choice(test, cfg.max_queries, replace=False).tolist())
        t0 = time.perf_counter()
        with tqdm(desc=f"build {it + 1}/{cfg.iterations}", unit="pair", leave=False, disable=not progress) as bar:
            report = build_models([ViewItem(clean[i][2], clean[i][1], (), clean[i][0], up=clean[i][3]) for i in train], classifier,
                                  BuildConfig(voxel=cfg.voxel, seed=cfg.seed + it, merge=not cfg.baseline),
                                  progress=lambda done: bar.update(done - bar.n), keep_decisions=truth is not None)
        if truth is not None:
            judged.append(_judge_build(report, [clean[i] for i in train], truth, cfg.voxel))
        index = build_index(report.models, cfg.voxel)
        build_s.append(time.perf_counter() - t0)
        per_obj = {lab: sum(m.label == lab for m in report.models) for lab in labels_all}
        models_per_object.append(float(np.mean(list(per_obj.values()))))
        correct = 0
        it_conf = np.zeros_like(confusion)
        for i in tqdm(test, desc=f"recognise {it + 1}/{cfg.iterations}", unit="view", leave=False, disable=not progress):
            vid, lab, c, _ = clean[i]
            r = recognize(c, index, alpha=cfg.alpha, shortlist_size=0 if cfg.baseline else cfg.shortlist,
                          margin=float("inf") if cfg.baseline else cfg.margin,
                          min_score=cfg.min_score, max_distance=None if cfg.baseline else cfg.max_distance,
                          seed=cfg.seed, validated=True,
                          ransac_iterations=cfg.ransac_iterations,
                          stranger_bar=cfg.stranger_bar, stranger_weight=cfg.stranger_weight)
            latencies.append(r.seconds * 1000)
            queries.append({"iteration": it, "view": vid, "label": lab, "predicted": r.label,
                            "best_label": r.meta.get("best_label"), "score": r.score, "ms": r.seconds * 1000,
                            "registrations": len(r.candidates)})
            it_conf[pos[lab], pos[r.label]] += 1
            correct += r.label == lab
        confusion += it_conf
        acc = correct / max(len(test), 1)
        iterations.append({"iteration": it, "accuracy": acc, "train_views": len(train), "test_views": len(test),
                           "models": len(report.models), "build_s": build_s[-1], "merges": report.merges,
                           "pair_tests": report.pairs_tested,
                           "per_label_accuracy": {lab: (float(it_conf[pos[lab], pos[lab]] / it_conf[pos[lab]].sum())
                                                        if it_conf[pos[lab]].sum() else None) for lab in labels_all}})
        outer.set_postfix(acc=f"{acc:.3f}")
        log.info("iteration %d: accuracy %.3f (%d test views, %d models, build %.1f s)", it, acc, len(test),
                 len(report.models), build_s[-1])
    accs = np.array([r["accuracy"] for r in iterations])
    lat = np.array(latencies) if latencies else np.zeros(1)
    keep_unknown = bool(confusion[:, -1].any())
    cols = labels_all + ([UNKNOWN] if keep_unknown else [])
    matrix = confusion if keep_unknown else confusion[:, :-1]
    compact = {}
    if judged:
        merges = sum(j["accepted"] for j in judged)
        compact = {"models_per_rest_pose": float(np.mean([j["models_per_rest_pose"] for j in judged])),
                   "wrong_merge_rate": sum(j["wrong"] for j in judged) / merges if merges else 0.0,
                   "merges_judged": merges}
    return {
        **compact,
        "method": "baseline" if cfg.baseline else "graph",
        "accuracy_mean": float(accs.mean()), "accuracy_std": float(accs.std()),
        "iterations": iterations,
        "confusion": {"labels": labels_all, "predicted": cols, "matrix": matrix.tolist()},
        "models_per_object": float(np.mean(models_per_object)),
        "timing": {"build_s": float(np.mean(build_s)), "recognize_ms_p50": float(np.percentile(lat, 50)),
                   "recognize_ms_p95": float(np.percentile(lat, 95)), "queries": int(len(latencies))},
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "queries": queries,
        "views": len(clean), "objects": len(labels_all), "skipped": skipped,
        "test_views": int(sum(r["test_views"] for r in iterations)),
        "views_needed": views_needed(cfg.train_fraction),
        "left_out": [o.to_dict(unit) for o in left_out],
    }


def _judge_build(report: object, train: list[tuple], truth: dict, voxel: float) -> dict:
    """One build's models per rest pose and its merges judged by the renderer's ground truth."""
    from .perception.preprocess import prepare
    from .render import MergeJudge, models_per_rest_pose

    clouds = {vid: prepare(c, voxel).cloud for vid, _, c, _ in train}  # the points the build registered
    judged = MergeJudge(truth, clouds, voxel).judge(report.decisions)  # type: ignore[attr-defined]
    views: dict[str, list[str]] = {}
    for vid, lab, _, _ in train:
        views.setdefault(lab, []).append(vid)
    per_label = models_per_rest_pose(report.models, truth, views)  # type: ignore[attr-defined]
    return {**judged, "models_per_rest_pose": float(np.mean(list(per_label.values()))) if per_label else 0.0}


#: The score bar the recogniser used before the descriptor bar, reported for comparison.
SCORE_BAR = 0.25


def is_stranger(query: dict, weight: float, stranger_bar: float | None) -> bool:
    """The post-registration open-set rule of :func:`recognize` applied to a recorded query."""
    if stranger_bar is None:
        return False
    return stranger_evidence(query["winner_distance"], query["view_spread"], query["score"], weight) > stranger_bar


def stranger_rule_rates(queries: list[dict], weight: float, stranger_bar: float,
                        max_distance: float | None = DEFAULT_MAX_DISTANCE) -> dict:
    """What the open-set rule with these constants does to recorded queries (:func:`evaluate_open_set`'s,
    run with the rule off): ``strangers_unknown``, and ``known_lost`` of the correctly recognised known ones."""
    known = [q for q in queries if q["known"] and q["best_label"] == q["label"]]
    strangers = [q for q in queries if not q["known"]]
    far = max_distance if max_distance is not None else float("inf")
    caught = float(np.mean([q["distance"] > far or is_stranger(q, weight, stranger_bar) for q in strangers]))
    lost = float(np.mean([q["distance"] > far or is_stranger(q, weight, stranger_bar) for q in known]))
    return {"strangers_unknown": caught, "known_lost": lost, "known_queries": len(known), "stranger_queries": len(strangers)}


def calibrate_stranger_rule(queries: list[dict], max_known_lost: float = 0.01,
                            weights: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0),
                            max_distance: float | None = DEFAULT_MAX_DISTANCE) -> dict:
    """The weight and bar of :func:`stranger_evidence` that answer the most strangers "unknown"
    while the whole rule (with the descriptor bar ``max_distance``) loses at most
    ``max_known_lost`` of the correctly recognised known queries.

    ``queries`` are :func:`evaluate_open_set`'s (run with the rule off); use the tuning objects'
    only. For each weight the bar is the lowest that keeps the loss within bounds; among weights
    that catch as many strangers, the one that loses fewer known queries wins.
    """
    known = [q for q in queries if q["known"] and q["best_label"] == q["label"]]
    strangers = [q for q in queries if not q["known"]]
    if not known or not strangers:
        raise ValueError("calibration needs correctly recognised known queries and strangers")
    far = max_distance if max_distance is not None else float("inf")
    allowed = int(np.floor(max_known_lost * len(known)))  # known queries the whole rule may lose
    near_known = [q for q in known if q["distance"] <= far]
    allowed_here = allowed - (len(known) - len(near_known))
    if allowed_here < 0 or not near_known:
        raise ValueError(f"the descriptor bar {max_distance} alone loses more than {max_known_lost:.0%} of the known queries")
    best: dict = {}
    for w in weights:
        ev = np.sort([stranger_evidence(q["winner_distance"], q["view_spread"], q["score"], w) for q in near_known])
        bar = float(ev[len(ev) - 1 - min(allowed_here, len(ev) - 1)])
        rates = stranger_rule_rates(queries, w, bar, max_distance)
        if not best or (rates["strangers_unknown"], -rates["known_lost"]) > (best["strangers_unknown"], -best["known_lost"]):
            best = {"stranger_weight": w, "stranger_bar": bar, **rates}
    return best


def evaluate_open_set(items: list[Item], config: EvalConfig | None = None,
                      classifier: MergeClassifier | None = None, known_fraction: float = 0.5,
                      strangers_per_object: int = 6, progress: bool = True) -> dict:
    """How "unknown" works: models of some objects, queries from them and from objects not in the database.

    Each iteration picks a random ``known_fraction`` of the objects, builds models from half of
    their views (as :func:`evaluate`) and queries the other half plus ``strangers_per_object``
    views of every other object. A known query counts as recognised when the answer is its label;
    a stranger should be answered "unknown". Reported for the descriptor bar ``config.max_distance``
    (the default) and, for comparison, for a score bar at :data:`SCORE_BAR`.
    """
    cfg = config or EvalConfig()
    rng = np.random.default_rng(cfg.seed + 1000)
    clean, _ = validated(items)
    labels = sorted({lab for _, lab, *_ in clean})
    if len(labels) < 2:
        raise ValueError("an open-set evaluation needs at least two objects")
    queries = []
    for it in tqdm(range(cfg.iterations), desc="open set", unit="iter", disable=not progress):
        n_known = min(max(1, int(round(len(labels) * known_fraction))), len(labels) - 1)
        known = set(rng.choice(labels, n_known, replace=False).tolist())
        known_idx = [i for i, (_, lab, *_) in enumerate(clean) if lab in known]
        train_local, test_local = split([clean[i][1] for i in known_idx], cfg.train_fraction, rng)
        train = [known_idx[i] for i in train_local]
        test = [known_idx[i] for i in test_local]
        for lab in sorted(set(labels) - known):
            idx = [i for i, (_, other, *_) in enumerate(clean) if other == lab]
            test += rng.permutation(idx)[:strangers_per_object].tolist()
        report = build_models([ViewItem(clean[i][2], clean[i][1], (), clean[i][0], up=clean[i][3]) for i in train], classifier,
                              BuildConfig(voxel=cfg.voxel, seed=cfg.seed + it))
        index = build_index(report.models, cfg.voxel)
        for i in test:
            vid, lab, c, _ = clean[i]
            # closed set here; both bars are applied to the answer below
            r = recognize(c, index, alpha=cfg.alpha, shortlist_size=cfg.shortlist, margin=cfg.margin,
                          min_score=0.0, max_distance=None, seed=cfg.seed, validated=True,
                          ransac_iterations=cfg.ransac_iterations)
            queries.append({"iteration": it, "label": lab, "known": lab in known, "best_label": r.label,
                            "score": r.score, "distance": min(cand.shortlist_distance for cand in r.candidates),
                            "winner_distance": r.meta["descriptor_distance"], "view_spread": r.meta["view_spread"]})

    def rates(unknown: Callable[[dict], bool]) -> dict:
        k = [q for q in queries if q["known"]]
        s = [q for q in queries if not q["known"]]
        return {"known_recognised": float(np.mean([q["best_label"] == q["label"] and not unknown(q) for q in k])),
                "known_answered_unknown": float(np.mean([unknown(q) for q in k])),
                "strangers_unknown": float(np.mean([unknown(q) for q in s])),
                "known_queries": len(k), "stranger_queries": len(s)}

    bar = cfg.max_distance if cfg.max_distance is not None else float("inf")

    def deployed(q: dict) -> bool:  # what recognize() answers "unknown" with its defaults
        return q["distance"] > bar or is_stranger(q, cfg.stranger_weight, cfg.stranger_bar)

    combined = rates(deployed)
    return {"objects": len(labels), "known_fraction": known_fraction, "iterations": cfg.iterations,
            "open_set": {"known_correct": combined["known_recognised"], "strangers_unknown": combined["strangers_unknown"]},
            "deployed": {"max_distance": cfg.max_distance, "stranger_weight": cfg.stranger_weight,
                         "stranger_bar": cfg.stranger_bar, **combined},
            "descriptor_bar": {"max_distance": cfg.max_distance, **rates(lambda q: q["distance"] > bar)},
            "score_bar": {"min_score": SCORE_BAR, **rates(lambda q: q["score"] < SCORE_BAR)},
            "no_bar": rates(lambda q: False), "queries": queries}
