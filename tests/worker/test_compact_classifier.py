"""The extended merge classifier: inputs beyond the seven metrics, choice by the share of wrong merges."""

from __future__ import annotations

import numpy as np
import pytest

from worker.perception.builder import evaluate_pair
from worker.perception.classifier import (
    EXTENDED_PATH,
    MergeClassifier,
    load_default,
    load_extended_default,
    retrain,
    train,
)
from worker.perception.cloud import Cloud
from worker.perception.errors import ModelError
from worker.perception.metrics import EXTENDED_NAMES, EXTRA_NAMES, METRIC_NAMES, merge_metrics, noise_estimate
from worker.perception.preprocess import DEFAULT_VOXEL, prepare


def _plane(n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    xy = rng.uniform(-0.05, 0.05, (n, 2))
    return np.column_stack([xy, rng.normal(0, sigma, n)])


def test_noise_estimate_follows_the_scatter_about_the_surface(rng: np.random.Generator) -> None:
    clean, noisy = noise_estimate(_plane(3000, 0.0, rng)), noise_estimate(_plane(3000, 0.002, rng))
    assert clean < 1e-9
    assert 0.0007 < noisy < 0.002  # a share of sigma: the local plane fits some of the scatter
    assert noise_estimate(_plane(5, 0.002, rng)) == 0.0  # too few points for a plane


def test_extended_pair_tests_carry_the_extra_inputs(rng: np.random.Generator) -> None:
    pts = np.vstack([_plane(2500, 0.001, rng), _plane(2500, 0.001, rng)[:, [2, 0, 1]] + [0.05, 0, 0.05]])
    colours = np.clip(0.5 + 0.3 * np.sin(pts * 60), 0, 1)
    base = prepare(Cloud(pts, colours), DEFAULT_VOXEL)
    target = prepare(Cloud(pts[::2] + [0.004, 0, 0], colours[::2]), DEFAULT_VOXEL)
    up = np.array([0.0, 0.0, 1.0])
    reg, plain, _ = evaluate_pair(target, base, None, 1.5 * DEFAULT_VOXEL, ups=(up, up))
    assert plain.extra == {}
    reg, m, p = evaluate_pair(target, base, load_extended_default(), 1.5 * DEFAULT_VOXEL, ups=(up, up))
    assert set(m.extra) == set(EXTRA_NAMES) and 0 <= p <= 1
    assert m.extra["fitness"] == pytest.approx(reg.fitness) and m.extra["rmse"] == pytest.approx(reg.inlier_rmse / DEFAULT_VOXEL)
    assert m.extra["d_err_noise"] == pytest.approx(m.d_err / (m.extra["noise"] * DEFAULT_VOXEL), rel=1e-6)
    assert list(m.to_dict()) == list(EXTENDED_NAMES) and m.as_vector().shape == (7,)
    assert np.isnan(merge_metrics(base.cloud, target.cloud, 0.006).as_vector(EXTENDED_NAMES)[-1])


def test_shipped_trees_name_their_features_and_bad_sets_are_refused() -> None:
    extended, paper = load_extended_default(), load_default()
    assert extended.features == EXTENDED_NAMES and paper.features == METRIC_NAMES
    assert EXTENDED_PATH.name == "merge_classifier_extended.json"
    assert extended.cv["wrong_share"] <= extended.cv["max_wrong_share"]
    doc = extended.to_dict()
    assert MergeClassifier.from_dict(doc).features == EXTENDED_NAMES
    with pytest.raises(ModelError, match="neither the paper's seven"):
        MergeClassifier.from_dict({**doc, "features": ["overlap", "noise"]})


def test_choice_by_wrong_share_and_retraining_an_extended_base(rng: np.random.Generator) -> None:
    n = 400
    x = rng.normal(size=(n, len(EXTENDED_NAMES)))
    y = (x[:, EXTENDED_NAMES.index("d_err_noise")] < -0.3).astype(int)  # the extra input decides
    y[rng.choice(n, 8, replace=False)] ^= 1  # a little label noise
    model = train(x, y, features=EXTENDED_NAMES, max_wrong_share=0.05, depths=(2, 3), leaves=(5,), neg_weights=(1.0,))
    taken = model.predict(x)
    assert model.features == EXTENDED_NAMES and taken.any()
    assert (y[taken] == 0).mean() <= 0.1 and model.cv["max_wrong_share"] == 0.05
    assert EXTENDED_NAMES[model.feature[0]] == "d_err_noise"
    # verdicts carry the seven metrics: retraining an extended base gives a seven-metric tree
    seven = retrain(model, x[:20, :7], y[:20], depths=(2,), leaves=(5,), neg_weights=(1.0,))
    assert seven.features == METRIC_NAMES and len(seven.training_set["y"]) == n + 20
    with pytest.raises(ValueError, match="unknown feature set"):
        train(x[:, :3], y, features=("overlap", "d_err", "noise"))


def test_a_gated_tree_is_the_seven_metric_tree_behind_the_gate(rng: np.random.Generator) -> None:
    from worker.perception.classifier import gated
    from worker.training import choose_gate

    paper = load_default()
    x = np.asarray(paper.training_set["x"])[:300]
    extra = np.column_stack([rng.uniform(0.8, 1.0, len(x)), rng.uniform(0.5, 0.9, len(x)),
                             rng.uniform(0.4, 0.7, len(x)), rng.uniform(0.9, 2.0, len(x))])
    rows = np.hstack([x, extra])
    tree = gated(paper, "d_err_noise", 1.5, 0.9)
    open_gate = rows[:, EXTENDED_NAMES.index("d_err_noise")] <= 1.5
    np.testing.assert_allclose(tree.probability(rows), np.where(open_gate, paper.probability(x), 0.0))
    assert tree.describe().startswith("d_err_noise <= 1.5") and MergeClassifier.from_dict(tree.to_dict()).depth == paper.depth + 1
    # the gate chosen accepts the most pairs within the wrong share: here every high-noise-ratio pair is bad
    y = ((paper.probability(x) >= paper.accept_threshold) & open_gate).astype(int)
    chosen = choose_gate(rows, y, paper, max_wrong_share=0.0)
    assert chosen.cv["wrong_share"] == 0.0 and chosen.cv["accepted"] == int(y.sum()) > 0
    with pytest.raises(ValueError, match="cannot gate"):
        gated(paper, "colour", 1.0, 0.5)
