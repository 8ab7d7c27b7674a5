"""The open-set rule: evidence, view spread, calibration, and `crowdgrasp evaluate --open-set` on real views."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from worker.cli import evaluate
from worker.datasets import read_manifest
from worker.evaluate import calibrate_stranger_rule, is_stranger
from worker.perception.descriptor import Descriptor
from worker.perception.recognition import MIN_SPREAD, ModelIndex, stranger_evidence, view_spread


def _descriptor(diameter: float) -> Descriptor:
    flat = np.full(64, 1 / 64)
    return Descriptor(flat, np.full(8, 1 / 8), np.full(16, 1 / 16), diameter, np.full(48, 1 / 48))


def test_evidence_grows_with_distance_and_falls_with_the_score():
    base = stranger_evidence(0.2, 0.1, 0.5, weight=3.0)
    assert base == pytest.approx(np.log(2.0) - 1.5)
    assert stranger_evidence(0.4, 0.1, 0.5, weight=3.0) > base
    assert stranger_evidence(0.2, 0.2, 0.5, weight=3.0) < base  # an object whose views vary more tolerates more
    assert stranger_evidence(0.2, 0.1, 0.8, weight=3.0) < base


def test_view_spread_is_the_median_nearest_other_view():
    assert view_spread([]) is None and view_spread([_descriptor(0.1)]) is None
    # only the size differs: distance 0.5 · |log ratio|; nearest others: log 2, log 1.5, log 1.5
    spread = view_spread([_descriptor(0.1), _descriptor(0.2), _descriptor(0.3)])
    assert spread == pytest.approx(0.5 * np.log(1.5))


def test_index_spread_falls_back_to_the_typical_one():
    from scipy.spatial import cKDTree

    from worker.perception.builder import ModelView, ObjectModel
    from worker.perception.cloud import Cloud
    from worker.perception.preprocess import prepare
    from worker.perception.recognition import IndexedModel

    cloud = Cloud(np.random.default_rng(0).uniform(0, 0.1, (200, 3)))
    prep = prepare(cloud, 0.004, outliers=False)

    def indexed(label: str, diameters: list[float]) -> IndexedModel:
        views = [ModelView(f"{label}{i}", np.eye(4), _descriptor(d)) for i, d in enumerate(diameters)]
        model = ObjectModel(label, label, cloud, views, [], 0.004)
        return IndexedModel(model, prep, cKDTree(prep.cloud.points), [v.descriptor for v in views])

    index = ModelIndex([indexed("a", [0.1, 0.2]), indexed("b", [0.1, 0.1001]), indexed("c", [0.1])], 0.004)
    assert index.spread["a"] == pytest.approx(0.5 * np.log(2))
    assert index.spread["b"] == MIN_SPREAD  # near-identical views: floored
    assert index.spread["c"] == pytest.approx(np.median([0.5 * np.log(2), 0.5 * np.log(1.001)]))


def _query(known: bool, distance: float, score: float, right: bool = True) -> dict:
    return {"known": known, "label": "x", "best_label": "x" if right else "y", "score": score,
            "distance": distance, "winner_distance": distance, "view_spread": 0.1}


def test_calibration_keeps_the_known_loss_and_uses_the_score_when_it_helps():
    rng = np.random.default_rng(4)
    # known: near and well registered; strangers: as near for half of them, but registering badly
    known = [_query(True, d, s) for d, s in zip(rng.uniform(0.05, 0.2, 200), rng.uniform(0.5, 0.8, 200))]
    strangers = [_query(False, d, s) for d, s in zip(rng.uniform(0.1, 0.4, 100), rng.uniform(0.1, 0.35, 100))]
    wrong = [_query(True, 0.3, 0.2, right=False)]  # a known query already lost does not count against the bar
    c = calibrate_stranger_rule(known + strangers + wrong, max_known_lost=0.01)
    assert c["known_lost"] <= 0.01
    assert c["stranger_weight"] > 0 and c["strangers_unknown"] > 0.9
    distance_only = calibrate_stranger_rule(known + strangers, max_known_lost=0.01, weights=(0.0,))
    assert distance_only["strangers_unknown"] < c["strangers_unknown"]
    assert is_stranger(strangers[0], c["stranger_weight"], c["stranger_bar"]) in (True, False)
    assert not is_stranger(strangers[0], 1.0, None)
    with pytest.raises(ValueError, match="needs"):
        calibrate_stranger_rule(known)


@pytest.fixture
def small_real_dataset(realdata, tmp_path):
    """Four views each of four real objects (mosd_dev), in the dataset folder format."""
    rows = ["cloud,label"]
    (tmp_path / "clouds").mkdir()
    picked: dict[str, int] = {}
    for e in read_manifest(realdata / "mosd_dev"):
        if e.label in {"cookie_tin", "pringles_can", "white_bowl", "teekanne_tea_box"} and picked.get(e.label, 0) < 4:
            picked[e.label] = picked.get(e.label, 0) + 1
            shutil.copy(e.path, tmp_path / "clouds" / e.path.name)
            rows.append(f"clouds/{e.path.name},{e.label}")
    (tmp_path / "manifest.csv").write_text("\n".join(rows) + "\n")
    return tmp_path


def test_evaluate_open_set_on_real_views(small_real_dataset, tmp_path):
    out = tmp_path / "r.json"
    res = CliRunner().invoke(evaluate, [str(small_real_dataset), "--iterations", "1", "--seed", "2", "--open-set",
                                        "--json", str(out)])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert set(doc["open_set"]) == {"known_correct", "strangers_unknown"}
    assert doc["accuracy_mean"] >= 0.75 and "confusion" in doc  # today's keys keep their meaning
    assert doc["open_set"]["known_correct"] >= 0.75
    assert doc["open_set"]["strangers_unknown"] >= 0.75
    detail = doc["open_set_detail"]["deployed"]
    assert detail["known_queries"] == 4 and detail["stranger_queries"] == 8  # two objects modelled, two views each held out
    assert "strangers answered unknown" in res.output
