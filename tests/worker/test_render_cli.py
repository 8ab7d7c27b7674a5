"""The dataset renderer and `crowdgrasp evaluate` / `crowdgrasp dataset render` end to end."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from worker.cli import evaluate, render_dataset
from worker.datasets import read_manifest
from worker.perception.io import read_cloud
from worker.render import OBJECTS_DIR

pytestmark = pytest.mark.skipif(not OBJECTS_DIR.exists(), reason="shared/objects is not available")


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    res = CliRunner().invoke(render_dataset, [str(out), "--objects", "plastic_apple,blue_cup", "--views", "4", "--seed", "3"])
    assert res.exit_code == 0, res.output
    return out


def test_rendered_views_are_segmented_kinect_clouds(small_dataset):
    entries = read_manifest(small_dataset)
    assert len(entries) == 8 and {e.label for e in entries} == {"plastic_apple", "blue_cup"}
    with open(small_dataset / "manifest.csv") as f:
        assert csv.reader(f).__next__()[:2] == ["cloud", "label"]
    from worker.training import surface_samples
    for e in entries:
        c = read_cloud(e.path)
        assert c.has_colors and 100 < len(c) < 20000
        assert 0.8 < np.median(c.points[:, 2]) < 2.0  # metres in front of the head Kinect
        # the recorded object pose puts the object's mesh where the cloud is (up to noise and edges)
        surf = surface_samples(e.label, 4000) @ e.object_pose[:3, :3].T + e.object_pose[:3, 3]
        from scipy.spatial import cKDTree
        d, _ = cKDTree(surf).query(c.points)
        assert np.median(d) < 0.006


def test_unknown_object_is_refused(tmp_path):
    res = CliRunner().invoke(render_dataset, [str(tmp_path), "--objects", "teapot"])
    assert res.exit_code != 0 and "unknown objects: teapot" in res.output


@pytest.mark.slow
def test_evaluate_writes_the_design_json(small_dataset, tmp_path):
    out = tmp_path / "eval.json"
    res = CliRunner().invoke(evaluate, [str(small_dataset), "--iterations", "2", "--seed", "1", "--json", str(out)])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    for key in ("accuracy_mean", "accuracy_std", "iterations", "confusion", "models_per_object", "timing"):
        assert key in doc
    assert len(doc["iterations"]) == 2 and all("accuracy" in it for it in doc["iterations"])
    assert doc["confusion"]["labels"] == ["blue_cup", "plastic_apple"]
    assert sum(map(sum, doc["confusion"]["matrix"])) == 2 * 4  # 2 test views per object per iteration
    assert set(doc["timing"]) >= {"build_s", "recognize_ms_p50", "recognize_ms_p95"}
    assert doc["accuracy_mean"] >= 0.75  # a red apple and a blue cup
    assert "accuracy" in res.output


def test_evaluate_rejects_a_folder_without_manifest(tmp_path):
    res = CliRunner().invoke(evaluate, [str(tmp_path)])
    assert res.exit_code != 0 and "manifest.csv" in res.output
