from __future__ import annotations

import json

import numpy as np
import pytest

from worker.perception.classifier import DEFAULT_PATH, FREE_PATH, MergeClassifier, load_default, load_free_default, retrain, train
from worker.perception.errors import ModelError
from worker.perception.metrics import MergeMetrics


def _data(rng, n=300):
    # successful merges: high overlap, small distance error; failures: the opposite, with overlap
    y = rng.random(n) < 0.4
    overlap = np.where(y, rng.uniform(0.6, 1.0, n), rng.uniform(0.0, 0.7, n))
    d_err = np.where(y, rng.uniform(0.001, 0.004, n), rng.uniform(0.003, 0.03, n))
    rest = rng.random((n, 5))
    return np.c_[overlap, d_err, rest], y.astype(int)


def test_train_bounds_false_positives_and_round_trips(rng, tmp_path):
    x, y = _data(rng)
    clf = train(x, y, max_fpr=0.03)
    assert clf.cv["fpr"] <= 0.03
    assert clf.cv["accuracy"] > 0.9
    assert clf.params["criterion"] == "entropy"
    path = tmp_path / "clf.json"
    clf.save(path)
    back = MergeClassifier.load(path)
    np.testing.assert_array_equal(back.predict(x), clf.predict(x))
    doc = json.loads(path.read_text())
    assert doc["version"] == 1 and len(doc["training_set"]["y"]) == len(y)
    good = MergeMetrics(0.95, 0.002, 0.1, 0.0, 0.0, 10, 0.001)
    bad = MergeMetrics(0.1, 0.02, 0.5, 0.3, 0.1, 300, 0.05)
    assert clf.accepts(good) and not clf.accepts(bad)


def test_retrain_keeps_the_old_training_set(rng):
    x, y = _data(rng, 200)
    base = train(x, y)
    x2, y2 = _data(rng, 50)
    again = retrain(base, x2, y2)
    assert again.cv["n"] == 250


def test_retrain_splits_folds_by_object_when_the_base_did(rng):
    """Verdict rows join the base's object groups under their own label; without groups on both
    sides the folds fall back to pairs; a group list of the wrong length is refused."""
    x, y = _data(rng, 240)
    objects = np.array([f"object_{k % 6}" for k in range(240)])
    base = train(x, y, groups=objects)
    assert base.cv["grouped_by"] == "object" and base.cv["folds"] == 6  # one object left out per fold
    x2, y2 = _data(rng, 30)
    again = retrain(base, x2, y2, groups_new=["mug"] * 30)
    assert again.cv["grouped_by"] == "object" and again.cv["folds"] == 7 and again.cv["n"] == 270
    assert again.training_set["groups"] == [str(o) for o in objects] + ["mug"] * 30
    assert "grouped_by" not in retrain(base, x2, y2).cv
    assert "grouped_by" not in retrain(train(x, y), x2, y2, groups_new=["mug"] * 30).cv
    with pytest.raises(ValueError, match="29 groups for 30"):
        retrain(base, x2, y2, groups_new=["mug"] * 29)


def test_many_objects_are_cross_validated_in_ten_folds(rng):
    x, y = _data(rng, 400)
    clf = train(x, y, groups=np.arange(400) % 40)
    assert clf.cv["folds"] == 10 and clf.cv["grouped_by"] == "object"


def test_single_class_is_refused(rng):
    with pytest.raises(ValueError, match="both"):
        train(rng.random((20, 7)), np.ones(20, int))


def test_wrong_file_is_refused(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ModelError):
        MergeClassifier.load(p)


def test_default_classifier_ships_with_its_figures():
    assert DEFAULT_PATH.exists()
    clf = load_default()
    for key in ("accuracy", "fpr", "n", "folds"):
        assert key in clf.cv
    assert clf.training_set["x"] and len(clf.training_set["x"]) == clf.cv["n"]
    assert clf.depth >= 1
    assert "rendered" in clf.provenance["source"]


def test_grouped_folds_estimate_unseen_objects(rng):
    """With groups, no object is split across folds: a rule that only memorised objects scores poorly."""
    n = 400
    objects = rng.integers(0, 8, n)
    y = (objects % 2 == 0).astype(int)  # success depends on the object only...
    x = np.c_[objects + rng.normal(0, 0.01, n), rng.random((n, 6))]  # ...which the first column identifies
    by_pairs = train(x, y, max_fpr=0.03)
    by_object = train(x, y, max_fpr=0.03, groups=objects)
    assert by_pairs.cv["accuracy"] > 0.95  # seen objects: memorised
    assert by_object.cv["accuracy"] < 0.8 and by_object.cv["grouped_by"] == "object"
    assert by_object.training_set["groups"] == [str(g) for g in objects]


def test_both_shipped_trees_say_which_registration_they_decide():
    assert FREE_PATH.exists()
    assert load_default().provenance["registration"] == "upright"
    assert load_free_default().provenance["registration"] == "free"
    assert load_default().cv["grouped_by"] == "object"


def test_the_upright_tree_learnt_from_no_held_out_object():
    """The benchmark's ten held-out objects stay unseen: none of them trained the shipped trees."""
    from worker.datasets import CLASSIFIER_OBJECTS, EVAL10_OBJECTS, TUNING_OBJECTS

    upright = load_default()
    assert set(upright.provenance["objects"]) == set(CLASSIFIER_OBJECTS) and not set(CLASSIFIER_OBJECTS) & set(EVAL10_OBJECTS)
    assert set(upright.training_set["groups"]) == set(CLASSIFIER_OBJECTS) and upright.cv["folds"] == len(CLASSIFIER_OBJECTS)
    assert set(load_free_default().provenance["objects"]) == set(TUNING_OBJECTS)
