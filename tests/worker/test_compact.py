"""Compact, correct models: the renderer's rest poses and true poses, and judging a build by them."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from worker.cli import _load_truth, render_dataset
from worker.datasets import read_manifest
from worker.perception.builder import ObjectModel, ViewItem, build_models
from worker.perception.cloud import Cloud
from worker.perception.io import read_cloud
from worker.perception.preprocess import DEFAULT_VOXEL, prepare
from worker.render import (
    OBJECTS_DIR,
    REST_POSE_DEGREES,
    MergeJudge,
    models_per_rest_pose,
    rest_pose_ids,
    rest_up,
    surface_verdict,
    truth_from_manifest,
)


def _tilted(degrees: float, azimuth: float = 0.0) -> np.ndarray:
    a, b = np.radians(degrees), np.radians(azimuth)
    return np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])


def test_rest_pose_ids_group_up_directions_within_the_bound() -> None:
    ups = [_tilted(0), _tilted(REST_POSE_DEGREES / 2, 90), _tilted(90), _tilted(180), _tilted(90, 3),
           _tilted(1.5 * REST_POSE_DEGREES)]
    assert rest_pose_ids(ups) == [0, 0, 1, 2, 1, 3]
    assert rest_pose_ids([]) == []


def test_rest_up_is_world_up_seen_from_the_object() -> None:
    # an object lying on its side (its +x pointing up), seen by a camera looking straight down
    object_world = np.eye(4)
    object_world[:3, :3] = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], dtype=float)  # object x -> world z
    camera_world = np.eye(4)
    camera_world[:3, :3] = np.diag([1.0, -1.0, -1.0])
    camera_world[:3, 3] = [0, 0, 1.5]
    object_camera = np.linalg.inv(camera_world) @ object_world
    np.testing.assert_allclose(rest_up(object_camera, camera_world), [1, 0, 0], atol=1e-12)


def test_a_merge_is_judged_against_where_its_views_points_lie_at_their_true_pose() -> None:
    v = DEFAULT_VOXEL
    rng = np.random.default_rng(0)
    clean = np.abs(rng.normal(0.0, 0.8 * v, 2000))  # a typical view: mean 0.64 v, p90 1.3 v at its true pose
    assert surface_verdict(clean, clean, v)
    assert surface_verdict(clean + 0.3 * v, clean, v)  # within the absolute bound
    assert not surface_verdict(clean + 0.5 * v, clean, v)  # mean 1.14 v: off the surface
    # a noisy view (table pixels bled in): even at its true pose it is over the absolute bound
    noisy = np.abs(rng.normal(0.0, 1.5 * v, 2000))  # mean 1.2 v
    assert surface_verdict(noisy, noisy, v)  # its own noise is not the merge's error
    assert surface_verdict(noisy + 0.2 * v, noisy, v)
    assert not surface_verdict(noisy + 0.3 * v, noisy, v)  # but it may not slide further than 0.25 v
    assert not surface_verdict(np.concatenate([noisy[:1700], noisy[1700:] + 3 * v]), noisy, v)  # nor move a part


def test_models_per_rest_pose_counts_models_over_covered_poses() -> None:
    truth = truth_from_manifest([(f"v{k}", {"object_pose": " ".join(["1"] * 16), "rest_pose": str(k % 2)})
                                 for k in range(4)])
    models = [ObjectModel(f"m{k}", "mug", Cloud(np.zeros((1, 3))), [], [], DEFAULT_VOXEL) for k in range(3)]
    assert models_per_rest_pose(models, truth, {"mug": ["v0", "v1", "v2"]}) == {"mug": 1.5}
    assert models_per_rest_pose(models, truth, {"mug": ["v0", "v2"]}) == {"mug": 3.0}
    # a manifest without the truth for every row gives none (the keys are then left out)
    assert truth_from_manifest([("v0", {"object_pose": " ".join(["1"] * 16)})]) == {}


pytestmark_render = pytest.mark.skipif(not OBJECTS_DIR.exists(), reason="shared/objects is not available")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("compact")
    res = CliRunner().invoke(render_dataset, [str(out), "--objects", "blue_cup,stapler_1", "--views", "4", "--seed", "5"])
    assert res.exit_code == 0, res.output
    return out


@pytestmark_render
def test_render_writes_each_views_rest_pose_and_true_pose(rendered) -> None:
    entries = read_manifest(rendered)
    assert len(entries) == 8
    for label in ("blue_cup", "stapler_1"):
        rows = [e for e in entries if e.label == label]
        ups = [rest_up(e.object_pose, e.camera_pose) for e in rows]
        for e, up in zip(rows, ups):
            written = np.array([float(x) for x in e.row["rest_up"].split()])
            np.testing.assert_allclose(written, up, atol=1e-4)
        # ids are the greedy grouping of the written directions, numbered per object from 0
        assert [int(e.row["rest_pose"]) for e in rows] == rest_pose_ids(ups)
    items = [(str(e.path.relative_to(rendered)), e.label, read_cloud(e.path), e.up) for e in entries]
    truth = _load_truth(str(rendered), items)
    assert truth is not None and set(truth) == {i[0] for i in items}


@pytestmark_render
def test_judge_tells_a_true_merge_from_a_wrong_one(rendered) -> None:
    entries = [e for e in read_manifest(rendered) if e.label == "stapler_1"]
    truth = truth_from_manifest([(e.row["cloud"], e.row) for e in entries])
    clouds = {e.row["cloud"]: prepare(read_cloud(e.path), DEFAULT_VOXEL).cloud for e in entries}
    a, b = entries[0], entries[1]
    true_tb = truth[a.row["cloud"]].object_pose @ np.linalg.inv(truth[b.row["cloud"]].object_pose)  # b's frame -> a's
    eye = np.eye(4).tolist()

    def decision(transformation: np.ndarray) -> dict:
        return {"label": "stapler_1", "base": a.row["cloud"], "target": b.row["cloud"], "accepted": True,
                "merged": True, "base_views": [{"view_id": a.row["cloud"], "transform": eye}],
                "target_views": [{"view_id": b.row["cloud"], "transform": eye}],
                "transformation": transformation.tolist()}

    judge = MergeJudge(truth, clouds, DEFAULT_VOXEL)
    assert not judge.is_wrong(decision(true_tb))
    shifted = true_tb.copy()
    shifted[:3, 3] += [0.03, 0.0, 0.0]  # 3 cm off: lies beside the object
    assert judge.is_wrong(decision(shifted))
    flipped = true_tb.copy()
    flipped[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ flipped[:3, :3]  # turned over in the camera frame
    assert judge.is_wrong(decision(flipped))
    verdict = judge.judge([decision(true_tb), decision(shifted), {**decision(flipped), "merged": False}])
    assert verdict["accepted"] == 2 and verdict["wrong"] == 1 and verdict["wrong_merge_rate"] == 0.5


@pytestmark_render
def test_a_build_of_rendered_views_is_judged_and_marks_its_merges(rendered) -> None:
    entries = [e for e in read_manifest(rendered) if e.label == "blue_cup"]
    items = [ViewItem(read_cloud(e.path), e.label, view_id=e.row["cloud"], up=e.up) for e in entries]
    report = build_models(items, keep_decisions=True)
    merged = [d for d in report.decisions if d["merged"]]
    assert len(merged) == report.merges == len(items) - len(report.models)
    assert all(d["accepted"] for d in merged)
    truth = truth_from_manifest([(e.row["cloud"], e.row) for e in entries])
    clouds = {i.view_id: prepare(i.cloud, DEFAULT_VOXEL).cloud for i in items}
    verdict = MergeJudge(truth, clouds, DEFAULT_VOXEL).judge(report.decisions)
    assert verdict["accepted"] == report.merges and 0 <= verdict["wrong"] <= verdict["accepted"]
    per_pose = models_per_rest_pose(report.models, truth, {"blue_cup": [i.view_id for i in items]})
    poses = len({truth[i.view_id].rest_pose for i in items})
    assert per_pose == {"blue_cup": len(report.models) / poses}


@pytestmark_render
def test_evaluate_reports_rest_pose_compactness_and_wrong_merges(rendered, tmp_path) -> None:
    import json

    from worker.cli import evaluate

    out = tmp_path / "eval.json"
    res = CliRunner().invoke(evaluate, [str(rendered), "--iterations", "1", "--json", str(out)])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["models_per_rest_pose"] > 0 and 0.0 <= doc["wrong_merge_rate"] <= 1.0
    assert doc["merges_judged"] == sum(it["merges"] for it in doc["iterations"])
    assert "models per rest pose" in res.output
