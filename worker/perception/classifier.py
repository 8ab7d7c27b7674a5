"""The merge classifier: a C4.5-style entropy decision tree over the seven merge metrics.

Trained with scikit-learn's CART using entropy (information-gain) splits on the continuous
metrics, the way C4.5 treats continuous attributes, then exported to plain JSON so a model file
can be read and applied without scikit-learn. The training picks, by stratified k-fold
cross-validation, the depth, leaf size, class weight and acceptance threshold with the best
accuracy among those whose false-positive rate (failed merges accepted) stays under a bound —
accepting a bad merge corrupts a model, so false positives cost more than misses (paper, §IV).

A classifier file holds the tree, the threshold, the training set, the cross-validated figures,
the format version and free-form provenance.

Two trees ship, one per kind of registration, because the metrics of the two kinds of candidate
merge are distributed differently (a tree trained on one accepts too many bad merges of the other):
``merge_classifier.json`` decides *upright* registrations (views whose up direction is known, as
every grasp record's is), ``merge_classifier_free.json`` six-degree-of-freedom ones (views in an
unknown frame, such as a dataset folder without camera poses).
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .errors import ModelError
from .metrics import EXTENDED_NAMES, METRIC_NAMES, MergeMetrics

#: The feature sets a classifier file may use: the paper's seven metrics, or those and the extra
#: inputs of :data:`worker.perception.metrics.EXTRA_NAMES`.
FEATURE_SETS: tuple[tuple[str, ...], ...] = (METRIC_NAMES, EXTENDED_NAMES)

log = logging.getLogger(__name__)

FORMAT = "crowdgrasp.merge_classifier"
VERSION = 1
DEFAULT_PATH = Path(__file__).resolve().parent.parent / "merge_classifier.json"
FREE_PATH = Path(__file__).resolve().parent.parent / "merge_classifier_free.json"
EXTENDED_PATH = Path(__file__).resolve().parent.parent / "merge_classifier_extended.json"
#: Cross-validation by object leaves one object out at a time up to this many objects.
MAX_LEAVE_ONE_OUT_GROUPS = 30
#: Stand-ins for colour metrics of colourless clouds: the worst values possible.
NAN_FILL = {"c_err": float(np.sqrt(3.0)), "c_avg": 3.0, "c_dev": 3.0}


def fill_missing(x: np.ndarray, features: tuple[str, ...] = METRIC_NAMES) -> np.ndarray:
    """Rows (N × len(features)) with NaN colour metrics set to their worst values and other NaNs to 0."""
    x = np.array(x, dtype=np.float64, copy=True).reshape(-1, len(features))
    for k, v in NAN_FILL.items():
        col = features.index(k)
        x[np.isnan(x[:, col]), col] = v
    return np.nan_to_num(x, nan=0.0, posinf=1e9)


@dataclass
class MergeClassifier:
    """A decision tree on the seven metrics; ``predict`` says whether a merge is successful."""

    feature: list[int]
    threshold: list[float]
    left: list[int]
    right: list[int]
    p_success: list[float]
    accept_threshold: float = 0.5
    features: tuple[str, ...] = METRIC_NAMES
    cv: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    training_set: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    version: int = VERSION

    # ------------------------------------------------------------------ inference
    def probability(self, metrics: MergeMetrics | np.ndarray) -> np.ndarray:
        """P(successful merge) of each row (the leaf's share of successful training pairs)."""
        x = fill_missing(metrics.as_vector(self.features) if isinstance(metrics, MergeMetrics) else metrics,
                         self.features)
        return self.probability_at_depth(x, len(self.left))  # no path is longer than the tree has nodes

    def probability_at_depth(self, x: np.ndarray, depth: int) -> np.ndarray:
        """P(successful merge) of each row of ``x`` (already filled) from this tree cut at ``depth``
        levels: the share of the node a row reaches there, or of its leaf if that comes first."""
        left, right = np.asarray(self.left), np.asarray(self.right)
        feature, threshold = np.asarray(self.feature), np.asarray(self.threshold)
        rows = np.arange(len(x))
        node = np.zeros(len(x), dtype=int)
        for _ in range(depth):
            inner = left[node] >= 0
            if not inner.any():
                break
            goes_left = x[rows, np.maximum(feature[node], 0)] <= threshold[node]
            node = np.where(inner, np.where(goes_left, left[node], right[node]), node)
        return np.asarray(self.p_success)[node]

    def predict(self, metrics: MergeMetrics | np.ndarray) -> np.ndarray:
        """Boolean array: accept each merge?"""
        return self.probability(metrics) >= self.accept_threshold

    def accepts(self, metrics: MergeMetrics) -> bool:
        """Whether one candidate merge is predicted successful."""
        return bool(self.predict(metrics)[0])

    @property
    def depth(self) -> int:
        def d(n: int) -> int:
            return 0 if self.left[n] < 0 else 1 + max(d(self.left[n]), d(self.right[n]))
        return d(0)

    def describe(self) -> str:
        """The tree as indented text rules."""
        lines: list[str] = []

        def walk(n: int, indent: str) -> None:
            if self.left[n] < 0:
                verdict = "merge" if self.p_success[n] >= self.accept_threshold else "reject"
                lines.append(f"{indent}-> {verdict} (p={self.p_success[n]:.2f})")
                return
            name = self.features[self.feature[n]]
            lines.append(f"{indent}{name} <= {self.threshold[n]:.5g}")
            walk(self.left[n], indent + "  ")
            lines.append(f"{indent}{name} > {self.threshold[n]:.5g}")
            walk(self.right[n], indent + "  ")

        walk(0, "")
        return "\n".join(lines)

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": self.version, "features": list(self.features),
                "accept_threshold": self.accept_threshold,
                "tree": {"feature": self.feature, "threshold": self.threshold, "left": self.left,
                         "right": self.right, "p_success": self.p_success},
                "cv": self.cv, "params": self.params, "provenance": self.provenance,
                "training_set": self.training_set}

    @classmethod
    def from_dict(cls, d: dict) -> MergeClassifier:
        if d.get("format") != FORMAT:
            raise ModelError(f"not a merge classifier file (format {d.get('format')!r})")
        if int(d.get("version", -1)) > VERSION:
            raise ModelError(f"merge classifier version {d.get('version')} is newer than supported {VERSION}")
        features = tuple(d["features"])
        if features not in FEATURE_SETS:
            raise ModelError(f"merge classifier features {d['features']} are neither the paper's seven "
                             f"{list(METRIC_NAMES)} nor the extended set {list(EXTENDED_NAMES)}")
        t = d["tree"]
        return cls([int(v) for v in t["feature"]], [float(v) for v in t["threshold"]],
                   [int(v) for v in t["left"]], [int(v) for v in t["right"]],
                   [float(v) for v in t["p_success"]], float(d["accept_threshold"]), features,
                   d.get("cv", {}), d.get("params", {}), d.get("training_set", {}), d.get("provenance", {}),
                   int(d["version"]))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> MergeClassifier:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (KeyError, ValueError, TypeError) as exc:
            raise ModelError(f"{path}: malformed merge classifier ({exc})") from exc


def gated(tree: MergeClassifier, feature: str, bound: float, accept_threshold: float,
          provenance: dict | None = None) -> MergeClassifier:
    """``tree`` behind a gate on one extended input: a pair whose ``feature`` exceeds ``bound`` is
    rejected (a leaf of P = 0), the others go down ``tree``, accepted at ``accept_threshold``. The
    result is one tree over :data:`EXTENDED_NAMES` (a seven-metric ``tree``'s splits keep their
    feature indices: the extended set begins with the seven)."""
    if tree.features not in FEATURE_SETS or feature not in EXTENDED_NAMES:
        raise ValueError(f"cannot gate a tree over {list(tree.features)} on {feature!r}")
    shift = 1  # the gate is node 0, the tree's nodes follow
    feat = [EXTENDED_NAMES.index(feature)] + [f if f < 0 else EXTENDED_NAMES.index(tree.features[f]) for f in tree.feature]
    thr = [float(bound)] + list(tree.threshold)
    left = [1] + [c + shift if c >= 0 else c for c in tree.left]
    right = [len(tree.feature) + 1] + [c + shift if c >= 0 else c for c in tree.right]
    p = [0.0] + list(tree.p_success)  # an inner node's share is never read
    # the reject leaf
    feat.append(-2)
    thr.append(-2.0)
    left.append(-1)
    right.append(-1)
    p.append(0.0)
    return MergeClassifier(feat, thr, left, right, p, float(accept_threshold), EXTENDED_NAMES,
                           params={"gate": {"feature": feature, "bound": float(bound)}, "base_params": tree.params},
                           provenance={**(provenance or {}), "base_provenance": {k: v for k, v in tree.provenance.items()
                                                                                  if k != "pairs"}},
                           cv={}, training_set={})


def load_default() -> MergeClassifier:
    """The classifier shipped for upright registrations (``worker/merge_classifier.json``)."""
    return MergeClassifier.load(DEFAULT_PATH)


def load_extended_default() -> MergeClassifier:
    """The classifier builds use for upright registrations when none is active
    (``worker/merge_classifier_extended.json``: the seven metrics and :data:`EXTRA_NAMES` inputs)."""
    return MergeClassifier.load(EXTENDED_PATH)


def load_free_default() -> MergeClassifier:
    """The classifier shipped for six-degree-of-freedom registrations (``worker/merge_classifier_free.json``)."""
    return MergeClassifier.load(FREE_PATH)


def _from_sklearn(tree: Any, accept_threshold: float, features: tuple[str, ...] = METRIC_NAMES) -> MergeClassifier:
    t = tree.tree_
    values = t.value[:, 0, :]
    classes = list(tree.classes_)
    pos = classes.index(1) if 1 in classes else None
    # sklearn stores (weighted) class fractions; recompute unweighted leaf shares is not possible
    # after class weighting, so p_success is the weighted share, which the threshold was tuned on.
    share = values[:, pos] / np.maximum(values.sum(axis=1), 1e-12) if pos is not None else np.zeros(len(values))
    return MergeClassifier([int(f) if f >= 0 else -1 for f in t.feature], [float(v) for v in t.threshold],
                           [int(v) for v in t.children_left], [int(v) for v in t.children_right],
                           [float(v) for v in share], accept_threshold, features)


def rates(y: np.ndarray, pred: np.ndarray) -> tuple[float, float, float]:
    """(accuracy, false-positive rate, true-positive rate) of decisions ``pred`` against labels ``y``."""
    acc = float((pred == y).mean())
    neg = y == 0
    fpr = float(pred[neg].mean()) if neg.any() else 0.0
    pos = y == 1
    tpr = float(pred[pos].mean()) if pos.any() else 0.0
    return acc, fpr, tpr


def train(x: np.ndarray, y: np.ndarray, *, max_fpr: float = 0.03, folds: int = 5, seed: int = 0,
          depths: tuple[int, ...] = (2, 3, 4, 5, 6, 8), leaves: tuple[int, ...] = (2, 5, 10, 20),
          neg_weights: tuple[float, ...] = (1.0, 2.0, 4.0),
          thresholds: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95),
          provenance: dict | None = None, groups: np.ndarray | None = None,
          features: tuple[str, ...] = METRIC_NAMES, max_wrong_share: float | None = None) -> MergeClassifier:
    """Train the merge classifier on rows ``x`` (N × len(features): the paper's seven metrics, or
    the extended set) and labels ``y`` (1 = successful merge).

    With ``max_wrong_share`` the bound is instead on the share of *accepted* pairs that are wrong
    (false discoveries: what corrupts models), and among the settings that hold it the one accepting
    the most successful merges wins (what keeps models few). Pairs drawn from builds, where most tests
    join different rest poses, need this: a false-positive rate of 1% there is many wrong merges.

    Model selection by stratified ``folds``-fold cross-validation: among the settings whose
    cross-validated false-positive rate is ≤ ``max_fpr`` the most accurate wins (ties: the
    shallower tree); if none qualifies, the lowest false-positive rate wins. The final tree is
    refitted on all the data. With ``groups`` (e.g. each pair's object) the folds leave one group
    out at a time (ten folds of whole groups beyond ``MAX_LEAVE_ONE_OUT_GROUPS`` groups), so the
    figures estimate how the tree does on objects it was not trained on.
    (Five folds of two objects each gave figures that moved by three points between two draws of
    the same objects' pairs, and chose trees whose false-positive rate did not hold on new objects.)
    """
    from sklearn.model_selection import LeaveOneGroupOut, StratifiedGroupKFold, StratifiedKFold
    from sklearn.tree import DecisionTreeClassifier

    if features not in FEATURE_SETS:
        raise ValueError(f"unknown feature set {list(features)}")
    x = fill_missing(x, features)
    y = np.asarray(y, dtype=int)
    if len(np.unique(y)) < 2:
        raise ValueError("training a merge classifier needs both successful and failed merges")
    if groups is not None:
        groups = np.asarray(groups)
        n_groups = len(np.unique(groups))
        if n_groups < 2:
            raise ValueError("cross-validation by group needs pairs from at least two groups")
        if n_groups <= MAX_LEAVE_ONE_OUT_GROUPS:
            splits = list(LeaveOneGroupOut().split(x, y, groups))
        else:  # many objects: ten folds of whole objects keep the search's cost bounded
            splits = list(StratifiedGroupKFold(10, shuffle=True, random_state=seed).split(x, y, groups))
    else:
        k = max(2, min(folds, int(np.bincount(y).min())))
        splits = list(StratifiedKFold(k, shuffle=True, random_state=seed).split(x, y))
    k = len(splits)
    # One tree per leaf size, class weight and fold, grown to the deepest depth searched: a shallower
    # tree's splits are this tree's first levels (each split is chosen greedily at its node, whatever the
    # depth limit), so its cross-validated probabilities are read off the deep tree cut at that depth.
    # That fits a sixth of the trees (a researcher's retraining took 15 s, now a few).
    cross_validated: dict[tuple[int, int, float], np.ndarray] = {}
    for leaf in leaves:
        for w in neg_weights:
            by_depth = {depth: np.zeros(len(y)) for depth in depths}
            for tr, te in splits:
                clf = DecisionTreeClassifier(criterion="entropy", max_depth=max(depths), min_samples_leaf=leaf,
                                             class_weight={0: w, 1: 1.0}, random_state=seed).fit(x[tr], y[tr])
                tree = _from_sklearn(clf, 0.5, features)
                for depth in depths:
                    by_depth[depth][te] = tree.probability_at_depth(x[te], depth)
            for depth in depths:
                cross_validated[(depth, leaf, w)] = by_depth[depth]
    best = None
    for depth in depths:
        for leaf in leaves:
            for w in neg_weights:
                probs = cross_validated[(depth, leaf, w)]
                for th in thresholds:
                    acc, fpr, tpr = rates(y, probs >= th)
                    if max_wrong_share is None:
                        ok = fpr <= max_fpr
                        key = (ok, acc if ok else -fpr, -depth, acc)
                    else:
                        taken = probs >= th
                        wrong = float((y[taken] == 0).mean()) if taken.any() else 0.0
                        ok = wrong <= max_wrong_share and bool(taken.any())
                        key = (ok, tpr if ok else -wrong, -depth, acc)
                    if best is None or key > best[0]:
                        best = (key, dict(max_depth=depth, min_samples_leaf=leaf, neg_weight=w, threshold=th),
                                dict(accuracy=acc, fpr=fpr, tpr=tpr, folds=k,
                                     wrong_share=float((y[probs >= th] == 0).mean()) if (probs >= th).any() else 0.0))
    assert best is not None
    _, params, cv = best
    clf = DecisionTreeClassifier(criterion="entropy", max_depth=params["max_depth"],
                                 min_samples_leaf=params["min_samples_leaf"],
                                 class_weight={0: params["neg_weight"], 1: 1.0}, random_state=seed).fit(x, y)
    model = _from_sklearn(clf, params["threshold"], features)
    train_acc, train_fpr, train_tpr = rates(y, model.predict(x))
    if max_wrong_share is not None:
        cv["max_wrong_share"] = max_wrong_share
    model.cv = {**cv, "n": int(len(y)), "n_success": int(y.sum()), "max_fpr": max_fpr,
                "train_accuracy": train_acc, "train_fpr": train_fpr}
    model.params = {**params, "criterion": "entropy"}
    model.training_set = {"features": list(features), "x": x.tolist(), "y": y.tolist()}
    if groups is not None:
        model.cv["grouped_by"] = "object"
        model.cv["groups"] = int(len(np.unique(groups)))
        model.training_set["groups"] = [str(g) for g in groups]
    model.provenance = {"trained_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                        **(provenance or {})}
    log.info("merge classifier: cv accuracy %.3f, fpr %.3f (%d pairs, depth %d)", cv["accuracy"], cv["fpr"],
             len(y), model.depth)
    return model


def retrain(base: MergeClassifier | None, x_new: ArrayLike, y_new: ArrayLike,
            groups_new: list[str] | np.ndarray | None = None, **kwargs: object) -> MergeClassifier:
    """Retrain from researcher verdicts: the new pairs plus ``base``'s training set, if any.

    With ``groups_new`` (each new pair's object label) and a base training set that has groups,
    the folds are split by object as the shipped tree's are; otherwise over pairs.

    Verdicts carry the seven metrics only (what a candidate merge stores), so the retrained tree is a
    seven-metric one; an extended ``base`` lends the first seven columns of its rows (the extended
    set begins with the seven)."""
    x_new = np.asarray(x_new, dtype=np.float64).reshape(-1, len(METRIC_NAMES))
    y_new = np.asarray(y_new, dtype=int)
    groups = None if groups_new is None else [str(g) for g in groups_new]
    if groups is not None and len(groups) != len(y_new):
        raise ValueError(f"{len(groups)} groups for {len(y_new)} new pairs")
    if base is not None and base.training_set.get("x"):
        base_y = base.training_set["y"]
        base_groups = base.training_set.get("groups")
        groups = list(base_groups) + groups if groups is not None and base_groups and len(base_groups) == len(base_y) else None
        x_new = np.vstack([np.asarray(base.training_set["x"], dtype=np.float64)[:, :len(METRIC_NAMES)], x_new])
        y_new = np.concatenate([np.asarray(base_y, dtype=int), y_new])
    return train(x_new, y_new, groups=None if groups is None else np.asarray(groups), **kwargs)  # type: ignore[arg-type]
