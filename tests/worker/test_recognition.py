"""Recognition on real clouds: the milk carton in a cluttered Kinect scene, grasps in the query frame."""

from __future__ import annotations

import numpy as np
import pytest

from worker.datasets import read_manifest
from worker.perception.builder import BuildConfig, ViewItem, build_models
from worker.perception.grasps import Grasp, pose_matrix
from worker.perception.io import read_cloud
from worker.perception.recognition import UNKNOWN, build_index, recognize
from worker.perception.segmentation import segment_tabletop


def _turn(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return pose_matrix([0.2, -0.1, 0.3], [np.sin(a / 2), 0, 0, np.cos(a / 2)])


@pytest.fixture(scope="module")
def milk_world():
    from tests.worker.conftest import REALDATA
    if not REALDATA.exists():
        pytest.skip("shared/realdata is not available")
    milk = read_cloud(REALDATA / "milk_color.pcd")
    # the model's view is moved to a frame of its own, so recognition must find the pose
    move = _turn(50)
    top = milk.points[milk.points[:, 1].argmin()]  # the carton's top, in the scene frame
    grasp_scene = pose_matrix(top, [0, 0, 0, 1])
    items = [ViewItem(milk.transformed(move), "milk", (Grasp(move @ grasp_scene, 5, 4, "top"),
                                                         Grasp(move @ pose_matrix(top + [0, 0.05, 0], [0, 0, 0, 1]), 5, 1, "side")),
                      "milk_color", viewpoint=move[:3, 3])]
    entries = read_manifest(REALDATA / "mosd_dev")
    for label in sorted({e.label for e in entries}):
        e = next(x for x in entries if x.label == label)
        items.append(ViewItem(read_cloud(e.path), label, (), e.path.name))
    report = build_models(items, None, BuildConfig(merge=False))
    scene = read_cloud(REALDATA / "milk_cartoon_all_small_clorox.pcd")
    return build_index(report.models), scene, grasp_scene


def test_tabletop_segments(milk_world):
    _, scene, _ = milk_world
    result = segment_tabletop(scene)
    assert len(result.segments) >= 3
    assert abs(np.linalg.norm(result.plane[:3]) - 1) < 1e-9
    for s in result.segments:
        assert np.all(s.bbox_min <= s.centroid) and np.all(s.centroid <= s.bbox_max)


@pytest.mark.slow
def test_milk_carton_recognised_in_the_cluttered_scene(milk_world):
    index, scene, grasp_scene = milk_world
    segments = segment_tabletop(scene).segments
    # the carton's segment: the one nearest the grasp recorded on its top
    carton = min(segments, key=lambda s: np.linalg.norm(s.centroid - grasp_scene[:3, 3]))
    answer = recognize(carton.cloud, index)
    assert answer.label == "milk"
    assert answer.score > 0.8
    # the other objects of the scene are not in the database: whatever they resemble, they score
    # far below the carton
    for s in segments[:4]:
        if s is not carton:
            assert recognize(s.cloud, index).score < answer.score - 0.3
    # the grasps come back in the scene's frame, best success rate first
    assert [g.grasp_id for g in answer.grasps] == ["top", "side"]
    assert np.linalg.norm(answer.grasps[0].pose[:3, 3] - grasp_scene[:3, 3]) < 0.01
    assert answer.grasps[0].success_rate == pytest.approx(0.8)


def test_no_models_answers_unknown(milk_world):
    _, scene, _ = milk_world
    from worker.perception.recognition import ModelIndex
    seg = segment_tabletop(scene).segments[0]
    assert recognize(seg.cloud, ModelIndex([], 0.004)).label == UNKNOWN


def test_whole_scene_answers_per_object(milk_world):
    from worker.perception.recognition import recognize_scene
    index, scene, grasp_scene = milk_world
    answers = recognize_scene(scene, index, max_objects=3)
    assert len(answers) == 3
    best = max(answers, key=lambda a: a["score"])
    assert best["label"] == "milk"
    assert np.linalg.norm(np.asarray(best["centroid"]) - grasp_scene[:3, 3]) < 0.2
    assert all(set(a) >= {"label", "score", "centroid", "bbox_min", "bbox_max", "grasps"} for a in answers)


def test_candidate_merge_for_researchers(milk_world):
    from tests.worker.conftest import REALDATA
    from worker.perception.builder import candidate_merge
    milk = read_cloud(REALDATA / "milk_color.pcd")
    out = candidate_merge(milk, milk.transformed(_turn(20)))
    assert set(out["metrics"]) == {"overlap", "d_err", "c_err", "c_avg", "c_dev", "size", "spread"}
    assert out["metrics"]["overlap"] > 0.9 and out["fitness"] > 0.9
