"""Algorithm 1: graph of accepted merges, transforms kept, new data merging into existing models."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from worker.perception.builder import BuildConfig, Deciders, ViewItem, build_models
from worker.perception.classifier import MergeClassifier, load_default, load_free_default
from worker.perception.cloud import Cloud
from worker.perception.grasps import Grasp, pose_matrix
from worker.perception.io import read_cloud
from worker.perception.store import model_from_bytes, model_to_bytes

ACCEPT_ALL = MergeClassifier([-1], [0.0], [-1], [-1], [1.0], 0.5)
REJECT_ALL = MergeClassifier([-1], [0.0], [-1], [-1], [0.0], 0.5)


def _turn(deg: float, shift: tuple[float, float, float]) -> np.ndarray:
    a = np.radians(deg)
    return pose_matrix(shift, [0, np.sin(a / 2), 0, np.cos(a / 2)])


@pytest.fixture
def views(realdata):
    cloud = read_cloud(realdata / "mosd_dev" / "clouds" / "cookie_tin_00.pcd")
    # three overlapping crops of one real view, each moved into its own frame
    x = cloud.points[:, 0]
    lo, hi = np.percentile(x, [0, 100])
    crops = [cloud.select(x < lo + 0.75 * (hi - lo)), cloud.select(x > lo + 0.25 * (hi - lo)),
             cloud.select((x > lo + 0.1 * (hi - lo)) & (x < lo + 0.9 * (hi - lo)))]
    moves = [np.eye(4), _turn(40, (0.1, 0, 0.05)), _turn(-30, (-0.05, 0.02, 0))]
    out = []
    for k, (c, m) in enumerate(zip(crops, moves)):
        grasp = Grasp(m @ pose_matrix([0.0, 0.1, 0.7], [0, 0, 0, 1]), 2, 1 + (k == 1), f"g{k}")
        out.append(ViewItem(c.transformed(m), "cookie_tin", (grasp,), f"v{k}", viewpoint=m[:3, 3]))
    return out, moves


def test_accepted_merges_collapse_into_one_model_with_every_transform(views):
    items, moves = views
    report = build_models(items, ACCEPT_ALL, BuildConfig())
    assert len(report.models) == 1 and report.merges == 2
    model = report.models[0]
    assert sorted(model.view_ids) == ["v0", "v1", "v2"]
    # every view's transform maps its frame into the model frame: the same physical point agrees
    probe = np.array([0.0, 0.1, 0.7, 1.0])
    placed = [v.transform @ moves[int(v.view_id[1])] @ probe for v in model.views]
    for p in placed[1:]:
        assert np.linalg.norm(p[:3] - placed[0][:3]) < 0.01
    # grasps were recorded at the same physical pose in each view: they coincide in the model frame
    pos = np.array([g.pose[:3, 3] for g in model.grasps])
    assert np.linalg.norm(pos - pos[0], axis=1).max() < 0.01
    assert {g.source_view for g in model.grasps} == {"v0", "v1", "v2"}


def test_rejected_merges_keep_one_model_per_view(views):
    items, _ = views
    report = build_models(items, REJECT_ALL, BuildConfig())
    assert len(report.models) == 3 and report.merges == 0 and report.pairs_tested == 3


def test_new_views_merge_into_existing_models(views):
    items, _ = views
    first = build_models(items[:2], ACCEPT_ALL, BuildConfig())
    assert len(first.models) == 1
    second = build_models(items[2:], ACCEPT_ALL, BuildConfig(), existing=first.models)
    assert len(second.models) == 1
    assert sorted(second.models[0].view_ids) == ["v0", "v1", "v2"]
    assert second.models[0].model_id == first.models[0].model_id


def test_unusable_views_are_skipped_and_reported(views):
    items, _ = views
    bad = [ViewItem(Cloud(np.zeros((0, 3))), "cookie_tin", (), "empty"),
           ViewItem(Cloud(items[0].cloud.points * 1000, items[0].cloud.colors), "mug", (), "millimetres"),
           ViewItem(Cloud(items[0].cloud.points), "mug", (), "greyscale")]
    report = build_models(items + bad, REJECT_ALL, BuildConfig())
    assert {v for v, _ in report.skipped} == {"empty", "millimetres", "greyscale"}
    reasons = dict(report.skipped)
    assert "empty" in reasons["empty"] and "scale" in reasons["millimetres"] and "colour" in reasons["greyscale"]
    assert {m.label for m in report.models} == {"cookie_tin"}


def test_baseline_keeps_every_view(views):
    items, _ = views
    report = build_models(items, None, BuildConfig(merge=False))
    assert len(report.models) == 3 and report.pairs_tested == 0


def test_model_blob_round_trip(views):
    items, _ = views
    model = build_models(items, ACCEPT_ALL, BuildConfig()).models[0]
    back = model_from_bytes(model_to_bytes(model))
    assert back.model_id == model.model_id and back.view_ids == model.view_ids
    np.testing.assert_allclose(back.cloud.points, model.cloud.points, atol=1e-6)
    np.testing.assert_allclose(back.views[1].transform, model.views[1].transform)
    assert [g.successes for g in back.grasps] == [g.successes for g in model.grasps]
    assert back.views[0].descriptor is not None


def test_progress_reports_a_running_total(views):
    items, _ = views
    seen: list[int] = []
    build_models(items, REJECT_ALL, BuildConfig(), progress=seen.append)
    assert seen == [1, 2, 3]


def test_decisions_describe_each_candidate_merge_so_it_can_be_rebuilt(views):
    """What a researcher judges: each node's views with their view → node transforms and the registration."""
    items, moves = views
    report = build_models(items, ACCEPT_ALL, BuildConfig(), keep_decisions=True)
    assert len(report.decisions) == report.pairs_tested == 4  # three first pairs, then the merged node re-tested
    probe = np.array([0.0, 0.1, 0.7, 1.0])
    for d in report.decisions:
        assert d["label"] == "cookie_tin" and set(d["metrics"]) >= {"overlap", "d_err", "spread"}
        assert d["base"] == d["base_views"][0]["view_id"] and d["target"] == d["target_views"][0]["view_id"]
        # the same physical point, through each node's views and the registration, lands in one place
        registration = np.asarray(d["transformation"])
        in_base = [np.asarray(v["transform"]) @ moves[int(v["view_id"][1])] @ probe for v in d["base_views"]]
        in_target = [registration @ np.asarray(v["transform"]) @ moves[int(v["view_id"][1])] @ probe
                     for v in d["target_views"]]
        for p in in_base + in_target:
            assert np.linalg.norm(p[:3] - in_base[0][:3]) < 0.01
    merged = [d for d in report.decisions if len(d["base_views"]) + len(d["target_views"]) == 3]
    assert len(merged) == 1


# the fixture's views differ by turns about the y axis, so +y is "up" in every view's frame
UP_Y = np.array([0.0, 1.0, 0.0])


def test_views_that_know_up_are_registered_upright_and_models_keep_it(views):
    items, moves = views
    upright = [replace(item, up=UP_Y) for item in items]
    report = build_models(upright, ACCEPT_ALL, BuildConfig(), keep_decisions=True)
    assert {d["registration"] for d in report.decisions} == {"upright"}
    (model,) = report.models
    np.testing.assert_allclose(model.meta["up"], UP_Y)
    probe = np.array([0.0, 0.1, 0.7, 1.0])  # one physical point, through every view's transform
    placed = [np.asarray(v.transform) @ moves[int(v.view_id[1])] @ probe for v in model.views]
    for p in placed:
        assert np.linalg.norm(p[:3] - placed[0][:3]) < 0.01
    # a later build registers new upright views onto the stored model upright too
    first = build_models(upright[:2], ACCEPT_ALL, BuildConfig())
    stored = model_from_bytes(model_to_bytes(first.models[0]))
    second = build_models(upright[2:], ACCEPT_ALL, BuildConfig(), existing=[stored], keep_decisions=True)
    assert [d["registration"] for d in second.decisions] == ["upright"] and len(second.models) == 1


def test_a_pair_without_an_up_direction_is_registered_in_six_degrees_of_freedom(views):
    items, _ = views
    mixed = [replace(items[0], up=UP_Y), items[1]]
    report = build_models(mixed, ACCEPT_ALL, BuildConfig(), keep_decisions=True)
    assert report.decisions[0]["registration"].startswith("ransac")
    # the merged model keeps the one known up direction, carried into the model frame
    np.testing.assert_allclose(report.models[0].meta["up"], UP_Y, atol=0.05)
    plain = build_models([replace(i, up=UP_Y) for i in items[:2]], ACCEPT_ALL, BuildConfig(upright=False),
                         keep_decisions=True)
    assert plain.decisions[0]["registration"].startswith("ransac")


def test_an_unusable_up_direction_skips_that_view(views):
    items, _ = views
    bad = [replace(items[0], view_id="zero-up", up=np.zeros(3)), replace(items[1], view_id="short-up", up=np.ones(2))]
    report = build_models(bad + items[2:], REJECT_ALL, BuildConfig())
    reasons = dict(report.skipped)
    assert set(reasons) == {"zero-up", "short-up"} and all("up direction" in r for r in reasons.values())
    assert [m.view_ids for m in report.models] == [["v2"]]


def test_each_kind_of_registration_has_its_classifier():
    shipped = Deciders.of(None)
    assert shipped.upright.provenance["registration"] == "upright"
    assert shipped.free.cv == load_free_default().cv and shipped.upright.cv == load_default().cv
    mine = Deciders.of(ACCEPT_ALL)
    assert mine.upright is ACCEPT_ALL and mine.free is ACCEPT_ALL
    assert Deciders.of(ACCEPT_ALL, REJECT_ALL).free is REJECT_ALL
