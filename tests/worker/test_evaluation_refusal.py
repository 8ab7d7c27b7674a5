"""An evaluation that would have no test view refuses instead of reporting 0% ± 0%; objects with too few
views are left out and named; the recognition answer lists each model once (real Kinect views)."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tests.conftest import REALDATA
from worker.cli import evaluate as evaluate_cli
from worker.evaluate import EvalConfig, EvaluationRefused, evaluate, split, train_count, views_needed
from worker.perception.builder import ViewItem, build_models
from worker.perception.io import read_cloud
from worker.perception.recognition import Candidate, best_per_model, build_index, recognize

CLOUDS = REALDATA / "mosd_dev" / "clouds"


def _items(views: dict[str, int]) -> list[tuple]:
    """``views[label]`` real views of each object, as evaluation items."""
    if not CLOUDS.exists():
        pytest.skip("shared/realdata is not available")
    return [(f"{label}_{i:02d}", label, read_cloud((CLOUDS / f"{label}_{i:02d}.pcd").read_bytes(), name=f"{label}_{i:02d}.pcd"))
            for label, n in views.items() for i in range(n)]


def _folder(tmp_path: Path, views: dict[str, int]) -> Path:
    (tmp_path / "clouds").mkdir()
    with (tmp_path / "manifest.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["cloud", "label"])
        for label, n in views.items():
            for i in range(n):
                name = f"{label}_{i:02d}.pcd"
                shutil.copy(CLOUDS / name, tmp_path / "clouds" / name)
                writer.writerow([f"clouds/{name}", label])
    return tmp_path


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.5, 0.9, 0.95])
def test_two_views_give_every_fraction_a_training_and_a_test_view(fraction: float) -> None:
    assert views_needed(fraction) == 2
    assert train_count(1, fraction) == 1  # one view can only train
    for n in range(2, 12):
        assert 1 <= train_count(n, fraction) <= n - 1
    train, test = split(["a", "a", "b"], fraction, np.random.default_rng(0))
    assert len(train) == 2 and len(test) == 1  # b's one view trains, a has one each side


def test_one_view_per_object_is_refused_with_which_objects_and_how_many() -> None:
    items = _items({"cookie_tin": 1, "white_bowl": 1})
    with pytest.raises(EvaluationRefused) as refused:
        evaluate(items, EvalConfig(iterations=1), progress=False)
    message = str(refused.value)
    assert "nothing to evaluate" in message and "at least 2 views (one to train on, one to test)" in message
    assert "cookie_tin has 1 view, needs at least 2" in message and "white_bowl has 1 view" in message
    assert [o.label for o in refused.value.left_out] == ["cookie_tin", "white_bowl"]
    assert "cookie_tin has 1 record" in refused.value.describe("record")


def test_no_views_at_all_is_refused() -> None:
    with pytest.raises(EvaluationRefused, match="no usable labelled records"):
        evaluate([], EvalConfig(iterations=1), progress=False, unit="record")
    with pytest.raises(EvaluationRefused, match="mug has 0 records"):
        evaluate([], EvalConfig(iterations=1), progress=False, also_labels={"mug"}, unit="record")


def test_objects_with_too_few_views_are_left_out_and_the_rest_evaluated() -> None:
    items = _items({"cookie_tin": 2, "white_bowl": 1})
    result = evaluate(items, EvalConfig(iterations=1, seed=3), progress=False)
    assert result["objects"] == 1 and result["confusion"]["labels"] == ["cookie_tin"]
    assert result["test_views"] == 1 and result["iterations"][0]["test_views"] == 1
    assert result["left_out"] == [{"object": "white_bowl", "views": 1, "needed": 2,
                                   "reason": "white_bowl has 1 view, needs at least 2"}]
    assert result["views"] == 2  # the left-out view neither trains nor is recognised


def test_the_cli_exits_non_zero_with_the_reason(tmp_path: Path) -> None:
    folder = _folder(tmp_path, {"cookie_tin": 1, "white_bowl": 1})
    out = tmp_path / "result.json"
    res = CliRunner().invoke(evaluate_cli, [str(folder), "--iterations", "1", "--json", str(out)])
    assert res.exit_code == 1, res.output
    assert "nothing to evaluate" in res.output and "cookie_tin has 1 view, needs at least 2" in res.output
    assert "0.0%" not in res.output and not out.exists()


def test_the_cli_names_the_objects_it_leaves_out(tmp_path: Path) -> None:
    folder = _folder(tmp_path, {"cookie_tin": 2, "white_bowl": 1})
    res = CliRunner().invoke(evaluate_cli, [str(folder), "--iterations", "1"])
    assert res.exit_code == 0, res.output
    assert "left out white_bowl has 1 view, needs at least 2" in res.output
    assert "1 objects, 2 views, 1 test views" in res.output


def _candidate(model_id: str, s_err: float) -> Candidate:
    return Candidate("mug", model_id, s_err, 0.01, 0.1, 0.5, 0.1, np.eye(4))


def test_best_per_model_keeps_each_models_best_registration() -> None:
    kept = best_per_model([_candidate("1", 1.0), _candidate("2", 0.9), _candidate("1", 0.8), _candidate("2", 0.95)])
    assert [(c.model_id, c.s_err) for c in kept] == [("1", 0.8), ("2", 0.9)]


def test_a_poorly_matching_cloud_lists_each_model_once() -> None:
    """A low first score makes the recogniser register the nearest model again with another seed: that
    retry must replace the model's first try, not list the model twice (the page showed model #1 twice)."""
    items = _items({"cookie_tin": 1, "white_bowl": 1})
    report = build_models([ViewItem(c, lab, (), vid) for vid, lab, c in items], None)
    for n, model in enumerate(report.models, 1):
        model.model_id = str(n)
    index = build_index(report.models)
    seen = []
    for name in ("pringles_can_00.pcd", "juice_carton_00.pcd"):  # neither object has a model: low scores
        r = recognize(read_cloud((CLOUDS / name).read_bytes(), name=name), index, max_distance=None)
        ids = [c.model_id for c in r.candidates]
        assert len(ids) == len(set(ids)), (name, ids)
        assert [c.s_err for c in r.candidates] == sorted(c.s_err for c in r.candidates)
        seen.append(1.0 - r.candidates[0].s_err)
    assert min(seen) < 0.25  # at least one of them took the retry path (RETRY_BELOW_SCORE)
