"""Candidate merges for researchers to judge, and the merge classifier retrained from their verdicts.

Candidates are recorded the way a model build records them (``record_candidates`` with the builder's
decision dicts) over real grasp records with real sensor clouds; their metric rows come from a real
registration (``candidate_merge``) or from the shipped classifier's training pairs (real tuning pairs).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from backend.core.blobstore import BlobStore
from backend.models import Grasp, Job, JobKind, MergeCandidate, MergeClassifierRow
from backend.services import merges
from tests.backend.conftest import Api, World, register, wait_for_job
from tests.backend.test_grasps import live_world, metadata, upload
from tests.conftest import REALDATA
from worker.jobs import start_job
from worker.perception.classifier import load_default
from worker.perception.io import read_cloud

CLOUDS = REALDATA / "mosd_dev" / "clouds"
VIEWS = ("cookie_tin_00.pcd", "cookie_tin_01.pcd", "cookie_tin_02.pcd", "pringles_can_00.pcd")
DEFAULT = load_default()
EYE = np.eye(4).tolist()
NEAR = DEFAULT.accept_threshold - 0.02  # a P(success) the classifier was unsure about
FAR = min(1.0, DEFAULT.accept_threshold + 0.37)


def _rot_z(degrees: float, shift: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[list[float]]:
    a = np.radians(degrees)
    m = np.eye(4)
    m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    m[:3, 3] = shift
    return m.tolist()


def _grasps(api: Api, w: World) -> list[dict]:
    """Real grasp records: the views above, uploaded by the robot during a live session."""
    out = []
    for k, name in enumerate(VIEWS):
        label = name.rsplit("_", 1)[0]
        response = upload(api, w.robot["token"], (CLOUDS / name).read_bytes(), metadata(raw_label=label),
                          filename=name, key=f"merge-{k}")
        assert response.status_code == 201, response.text
        out.append(response.json())
    return out


def _job(api: Api, study_id: int | None) -> int:
    with api.session() as db:
        job = Job(kind=JobKind.model_build, params={"study_id": study_id})
        db.add(job)
        db.commit()
        return job.id


def _decision(label: str, base: list[tuple[int | str, list]], target: list[tuple[int | str, list]],
              metrics: dict[str, float], p: float, transformation: list | None = None, **extra: object) -> dict:
    return {"label": label, "base": str(base[0][0]), "target": str(target[0][0]),
            "base_views": [{"view_id": str(v), "transform": t} for v, t in base],
            "target_views": [{"view_id": str(v), "transform": t} for v, t in target],
            "transformation": transformation or EYE, "metrics": metrics, "p_success": p,
            "accepted": p >= DEFAULT.accept_threshold, "fitness": 0.5, "descriptor_gap": 0.1, **extra}


def _training_metrics(k: int) -> tuple[dict[str, float], int]:
    """The k-th real tuning pair of the shipped classifier: its metric row and its label."""
    row = DEFAULT.training_set["x"][k]
    return dict(zip(merges.METRIC_NAMES, map(float, row))), int(DEFAULT.training_set["y"][k])


def _record(api: Api, job_id: int, study_id: int | None, decisions: list[dict], classifier_id: int | None = None) -> int:
    with api.session() as db:
        added = merges.record_candidates(db, job_id, study_id, decisions, classifier_id)
        db.commit()
    return added


@pytest.fixture
def world(api: Api) -> Iterator[tuple[World, str, list[dict]]]:
    w, participant, _ = live_world(api)
    yield w, participant, _grasps(api, w)


# --- candidates: recording, listing, filters, order -------------------------------------------------

def test_record_list_filter_and_order_candidates(api: Api, world: tuple[World, str, list[dict]]) -> None:
    w, participant, grasps = world
    g = [x["id"] for x in grasps]
    study = w.study["id"]
    from worker.perception.builder import candidate_merge

    real = candidate_merge(read_cloud(CLOUDS / VIEWS[0]), read_cloud(CLOUDS / VIEWS[1]))
    job = _job(api, study)
    near, _ = _training_metrics(0)
    decisions = [
        _decision("cookie_tin", [(g[0], EYE)], [(g[1], EYE)], real["metrics"], real["p_success"],
                  real["transformation"]),
        _decision("cookie_tin", [(g[0], EYE), (g[1], _rot_z(30))], [(g[2], EYE)], near, NEAR),  # nearest the threshold
        _decision("cookie_tin", [(g[1], EYE)], [(g[2], EYE)], {**near, "c_err": float("nan")}, FAR),
        _decision("pringles_can", [(g[3], EYE)], [(g[0], EYE)], near, float("nan")),  # undecided: last
        _decision("mug", [("mug_00.pcd", EYE)], [("mug_01.pcd", EYE)], near, 0.6),  # a dataset-folder build
        {"label": "cookie_tin", "base_views": [{"view_id": "1", "transform": [[1, 0], [0, 1]]}],
         "target_views": [{"view_id": "2", "transform": EYE}], "transformation": EYE, "metrics": near},
    ]
    assert _record(api, job, study, decisions) == 4
    other_job = _job(api, None)
    assert _record(api, other_job, None, decisions[1:2]) == 1

    page = api.get("/merges", w.researcher).json()
    assert page["total"] == 5 and page["limit"] == 50 and page["offset"] == 0
    ids = [c["id"] for c in page["items"]]
    first = page["items"][0]
    assert first["p_success"] == pytest.approx(NEAR) and first["accept_threshold"] == pytest.approx(DEFAULT.accept_threshold)
    margins = [abs(c["p_success"] - c["accept_threshold"]) for c in page["items"] if c["p_success"] is not None]
    assert margins == sorted(margins) and page["items"][-1]["p_success"] is None
    colourless = next(c for c in page["items"] if c["p_success"] == pytest.approx(FAR))
    assert colourless["metrics"]["c_err"] is None and set(colourless["metrics"]) == set(merges.METRIC_NAMES)
    assert colourless["accepted"] and colourless["verdict"] is None and colourless["classifier_id"] is None
    with_real = next(c for c in page["items"] if c["label"] == "cookie_tin" and c["base_view_ids"] == [str(g[0])]
                     and c["target_view_ids"] == [str(g[1])])
    assert with_real["metrics"]["overlap"] == pytest.approx(real["metrics"]["overlap"])
    assert np.allclose(with_real["transformation"], real["transformation"]) and with_real["job_id"] == job
    two_views = api.get(f"/merges/{first['id']}", w.researcher).json()
    assert two_views["base_view_ids"] == [str(g[0]), str(g[1])] and np.allclose(two_views["base_transforms"][1], _rot_z(30))

    newest = api.get("/merges?order=newest", w.researcher).json()["items"]
    assert [c["id"] for c in newest] == sorted(ids, reverse=True)
    assert api.get(f"/merges?job_id={job}", w.researcher).json()["total"] == 4
    assert api.get(f"/merges?study_id={study}", w.researcher).json()["total"] == 4
    assert api.get("/merges?label=pringles_can", w.researcher).json()["total"] == 1
    assert api.get("/merges?label=nothing", w.researcher).json()["total"] == 0
    second = api.get("/merges?limit=2&offset=1", w.researcher).json()
    assert [c["id"] for c in second["items"]] == ids[1:3] and second["total"] == 5

    # verdicts: recorded with who and when, changed, withdrawn
    me = api.get("/users/me", w.researcher).json()
    judged = api.put(f"/merges/{first['id']}/verdict", w.researcher, json={"merge": True})
    assert judged.status_code == 200, judged.text
    assert judged.json()["verdict"] is True and judged.json()["judged_by"] == me["id"] and judged.json()["judged_at"]
    assert api.put(f"/merges/{ids[1]}/verdict", w.admin, json={"merge": False}).json()["verdict"] is False
    assert [c["id"] for c in api.get("/merges?verdict=merge", w.researcher).json()["items"]] == [first["id"]]
    assert [c["id"] for c in api.get("/merges?verdict=reject", w.researcher).json()["items"]] == [ids[1]]
    assert api.get("/merges?verdict=judged", w.researcher).json()["total"] == 2
    assert api.get("/merges?verdict=pending", w.researcher).json()["total"] == 3
    assert api.put(f"/merges/{first['id']}/verdict", w.researcher, json={"merge": False}).json()["verdict"] is False
    assert api.get("/merges?verdict=reject", w.researcher).json()["total"] == 2
    cleared = api.delete(f"/merges/{first['id']}/verdict", w.researcher).json()
    assert cleared["verdict"] is None and cleared["judged_by"] is None and cleared["judged_at"] is None
    assert api.get("/merges?verdict=judged", w.researcher).json()["total"] == 1

    # who may: researchers and admins; participants 403, anonymous 401; bad input 404/422
    for method, path, body in (("get", "/merges", None), ("get", f"/merges/{ids[0]}", None),
                               ("get", f"/merges/{ids[0]}/cloud.ply", None),
                               ("put", f"/merges/{ids[0]}/verdict", {"merge": True}),
                               ("delete", f"/merges/{ids[0]}/verdict", None),
                               ("post", "/merge-classifiers", {}), ("get", "/merge-classifiers", None),
                               ("post", "/merge-classifiers/default/activate", None)):
        kw = {"json": body} if body is not None else {}
        assert getattr(api, method)(path, participant, **kw).status_code == 403, (method, path)
        assert getattr(api, method)(path, None, **kw).status_code == 401, (method, path)
    assert api.get(f"/merges/{ids[0]}", w.researcher).json()["verdict"] is None  # the refused PUTs changed nothing
    missing = api.get("/merges/999999", w.researcher)
    assert missing.status_code == 404 and missing.json()["detail"] == "merge candidate 999999 not found"
    assert api.put("/merges/999999/verdict", w.researcher, json={"merge": True}).status_code == 404
    assert api.delete("/merges/999999/verdict", w.researcher).status_code == 404
    assert api.get("/merges/999999/cloud.ply", w.researcher).status_code == 404
    assert api.get("/merges/0", w.researcher).status_code == 422
    assert api.get("/merges?verdict=maybe", w.researcher).status_code == 422
    assert api.get("/merges?order=random", w.researcher).status_code == 422
    assert api.put(f"/merges/{ids[0]}/verdict", w.researcher, json={"merge": True, "x": 1}).status_code == 422
    assert api.put(f"/merges/{ids[0]}/verdict", w.researcher, json={}).status_code == 422


# --- the candidate cloud ----------------------------------------------------------------------------

def test_candidate_cloud_ply_puts_both_sides_in_the_base_frame(api: Api, world: tuple[World, str, list[dict]]) -> None:
    w, _, grasps = world
    g = [x["id"] for x in grasps]
    t_base, t_target, registration = _rot_z(20, (0.1, 0, 0)), _rot_z(-45, (0, 0.2, 0)), _rot_z(90, (0, 0, 0.3))
    metrics, _ = _training_metrics(1)
    job = _job(api, w.study["id"])
    _record(api, job, w.study["id"], [_decision("cookie_tin", [(g[0], EYE), (g[1], t_base)], [(g[2], t_target)],
                                                metrics, 0.3, registration)])
    candidate = api.get("/merges", w.researcher).json()["items"][0]
    clouds = [read_cloud(CLOUDS / name) for name in VIEWS[:3]]
    n_base = len(clouds[0]) + len(clouds[1])

    response = api.get(f"/merges/{candidate['id']}/cloud.ply", w.researcher)
    assert response.status_code == 200 and response.headers["content-type"] == "application/octet-stream"
    assert int(response.headers["x-base-points"]) == n_base
    ply = read_cloud(response.content, name="merge.ply")
    assert len(ply) == n_base + len(clouds[2]) == sum(x["cloud_points"] for x in grasps[:3])
    expected = np.concatenate([clouds[0].points, clouds[1].transformed(t_base).points,
                               clouds[2].transformed(np.asarray(registration) @ np.asarray(t_target)).points])
    assert np.allclose(ply.points, expected, atol=1e-5)
    assert np.allclose(ply.colors[:len(clouds[0])], clouds[0].colors, atol=1 / 255)

    tinted = read_cloud(api.get(f"/merges/{candidate['id']}/cloud.ply?tint=true", w.researcher).content, name="t.ply")
    assert len(tinted) == len(ply) and np.allclose(tinted.points, ply.points)
    base_rgb, target_rgb = tinted.colors[:n_base], tinted.colors[n_base:]
    assert (base_rgb[:, 2] > base_rgb[:, 0] + 0.2).all() and (target_rgb[:, 0] > target_rgb[:, 2] + 0.2).all()
    assert (target_rgb[:, 1] > target_rgb[:, 2]).all()  # orange: red > green > blue

    # a view's cloud gone from the blob store, or its grasp deleted: a clear 409, never a 500
    blob = BlobStore(api.settings.blob_root).path_for(grasps[2]["cloud_sha256"])
    blob.rename(blob.with_suffix(".away"))
    gone = api.get(f"/merges/{candidate['id']}/cloud.ply", w.researcher)
    assert gone.status_code == 409 and f"grasp {g[2]}" in gone.json()["detail"] and "missing" in gone.json()["detail"]
    blob.with_suffix(".away").rename(blob)
    blob.chmod(0o644)
    blob.write_bytes(b"damaged")
    damaged = api.get(f"/merges/{candidate['id']}/cloud.ply", w.researcher)
    assert damaged.status_code == 409 and "unreadable" in damaged.json()["detail"]
    with api.session() as db:
        db.delete(db.get(Grasp, g[1]))
        db.commit()
    deleted = api.get(f"/merges/{candidate['id']}/cloud.ply", w.researcher)
    assert deleted.status_code == 409 and f"grasp {g[1]} no longer exists" in deleted.json()["detail"]


# --- classifiers: training in process, activation rules ---------------------------------------------

def _train_in_process(api: Api, params: dict, user_token: str) -> dict:
    """What the Celery task does, run here: the job row, then run_training against the test database."""
    from worker import merge_tasks

    me = api.get("/users/me", user_token).json()
    with api.session() as db:
        job = Job(kind=JobKind.merge_training, params=params, created_by=me["id"])
        db.add(job)
        db.commit()
        job_id = job.id
    start_job(job_id, api.settings.sqlalchemy_url)
    merge_tasks.run_training(job_id, params, api.settings, lambda *a, **k: None)
    return api.get(f"/jobs/{job_id}", user_token).json()


def _judge_training_pairs(api: Api, w: World, grasps: list[dict], n: int, study_id: int | None) -> list[int]:
    """Record n candidates with real tuning-pair metrics and judge each as its tuning label says."""
    g = [x["id"] for x in grasps]
    job = _job(api, study_id)
    pairs = [_training_metrics(k) for k in range(0, 4 * n, 4)][:n]
    _record(api, job, study_id, [_decision("cookie_tin", [(g[k % 3], EYE)], [(g[(k + 1) % 3], EYE)], m,
                                           float(DEFAULT.probability(np.array([list(m.values())]))[0]))
                                 for k, (m, _) in enumerate(pairs)])
    ids = [c["id"] for c in api.get(f"/merges?job_id={job}&order=newest&limit=500", w.researcher).json()["items"]]
    for cid, (_, label) in zip(sorted(ids), pairs):
        assert api.put(f"/merges/{cid}/verdict", w.researcher, json={"merge": bool(label)}).status_code == 200
    return sorted(ids)


def test_train_and_activate_merge_classifiers(api: Api, world: tuple[World, str, list[dict]],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from worker import merge_tasks

    w, _, grasps = world
    study = w.study["id"]
    listing = api.get("/merge-classifiers", w.researcher).json()
    assert listing["active_id"] is None and listing["items"] == []
    assert listing["default"]["source"] == "shipped" and listing["default"]["active"] and listing["default"]["id"] is None
    shipped = api.get("/merge-classifiers/default", w.researcher).json()
    assert shipped["tree"] == DEFAULT.describe() and shipped["depth"] == DEFAULT.depth
    assert shipped["n_pairs"] == len(DEFAULT.training_set["y"]) and "pairs" not in shipped["provenance"]

    # nothing judged yet: a clear 409 and no job
    refused = api.post("/merge-classifiers", w.researcher, json={"study_id": study})
    assert refused.status_code == 409 and "no judged merge candidates" in refused.json()["detail"]
    assert api.post("/merge-classifiers", w.researcher, json={"study_id": 999999}).status_code == 404
    assert api.post("/merge-classifiers", w.researcher, json={"max_fpr": 2}).status_code == 422
    ids = _judge_training_pairs(api, w, grasps, 12, study)
    other = api.post("/merge-classifiers", w.researcher, json={"study_id": study + 1000})
    assert other.status_code == 404
    with api.session() as db:
        assert db.query(Job).filter(Job.kind == JobKind.merge_training).count() == 0

    first = _train_in_process(api, {"study_id": study, "max_fpr": 0.03, "activate": True}, w.researcher)
    assert first["status"] == "succeeded", first
    result = first["result"]
    assert result["n_verdicts"] == 12 and result["n_pairs"] == len(DEFAULT.training_set["y"]) + 12
    assert result["fpr"] <= 0.03 and result["activated"] and result["not_activated_because"] is None
    assert 0 <= result["accuracy"] <= 1 and 0 <= result["tpr"] <= 1 and result["base_classifier_id"] is None
    row_id = result["classifier_id"]
    with api.session() as db:
        model, active_id = merge_tasks.load_active_classifier(db, BlobStore(api.settings.blob_root))
    assert active_id == row_id and model.provenance["verdict_candidate_ids"] == ids
    assert len(model.training_set["y"]) == result["n_pairs"]
    detail = api.get(f"/merge-classifiers/{row_id}", w.researcher).json()
    assert detail["active"] and detail["source"] == "trained" and detail["version"] == 1
    assert detail["tree"] == model.describe() and detail["cv"]["fpr"] == result["fpr"]
    assert detail["n_verdicts"] == 12 and detail["study_id"] == study
    listing = api.get("/merge-classifiers", w.researcher).json()
    assert listing["active_id"] == row_id and not listing["default"]["active"]

    # retraining from the active one counts each verdict once (a changed verdict replaces the old one)
    assert api.put(f"/merges/{ids[0]}/verdict", w.researcher, json={"merge": True}).status_code == 200
    elsewhere = _judge_training_pairs(api, w, grasps, 2, None)  # two verdicts outside the study
    second = _train_in_process(api, {"study_id": None, "max_fpr": 0.03, "activate": False}, w.researcher)["result"]
    assert second["n_pairs"] == result["n_pairs"] + 2 and second["base_classifier_id"] == row_id
    assert second["n_verdicts"] == second["new_verdicts"] == 14 and second["carried_verdicts"] == 0
    assert not second["activated"] and "activate=false" in second["not_activated_because"]
    with api.session() as db:
        assert merges.active_classifier_row(db).id == row_id
    assert api.post(f"/merge-classifiers/{second['classifier_id']}/activate", w.researcher).json()["active"]

    # over its false-positive bound: stored, not activated, and manual activation needs force;
    # trained on the study's verdicts from a base that also learnt two others, it carries those over
    real_retrain = merge_tasks.retrain

    def loose(*args: object, **kwargs: object):  # noqa: ANN202
        model = real_retrain(*args, **kwargs)
        model.cv["fpr"] = 0.2
        return model

    monkeypatch.setattr(merge_tasks, "retrain", loose)
    third = _train_in_process(api, {"study_id": study, "max_fpr": 0.05, "activate": True}, w.researcher)["result"]
    assert not third["activated"] and "above max_fpr 0.050" in third["not_activated_because"] and third["version"] == 3
    assert third["carried_verdicts"] == 2 and third["new_verdicts"] == 12 and third["n_pairs"] == second["n_pairs"]
    with api.session() as db:
        third_model = merges.load_classifier(BlobStore(api.settings.blob_root), db.get(MergeClassifierRow, third["classifier_id"]))
    assert third_model.provenance["verdict_candidate_ids"] == elsewhere + ids
    refused = api.post(f"/merge-classifiers/{third['classifier_id']}/activate", w.researcher)
    assert refused.status_code == 409 and "force=true" in refused.json()["detail"]
    forced = api.post(f"/merge-classifiers/{third['classifier_id']}/activate?force=true", w.researcher)
    assert forced.status_code == 200 and forced.json()["active"]

    # at most one active, always; back to the shipped tree and to a trained one again
    listing = api.get("/merge-classifiers", w.researcher).json()
    assert [c["active"] for c in listing["items"]] == [True, False, False]
    back = api.post("/merge-classifiers/default/activate", w.researcher)
    assert back.status_code == 200 and back.json()["source"] == "shipped" and back.json()["active"]
    with api.session() as db:
        assert merge_tasks.load_active_classifier(db, BlobStore(api.settings.blob_root))[1] is None
    assert api.post(f"/merge-classifiers/{row_id}/activate", w.admin).json()["active"]
    assert api.get("/merge-classifiers", w.researcher).json()["active_id"] == row_id

    # a classifier whose file is gone: 409 to read or activate, and builds fall back to the shipped one
    with api.session() as db:
        sha = db.get(MergeClassifierRow, row_id).blob_sha256
    BlobStore(api.settings.blob_root).path_for(sha).unlink()
    assert api.get(f"/merge-classifiers/{row_id}", w.researcher).status_code == 409
    assert api.post(f"/merge-classifiers/{row_id}/activate", w.researcher).status_code == 409
    with api.session() as db:
        assert merge_tasks.load_active_classifier(db, BlobStore(api.settings.blob_root))[1] is None
    assert api.get("/merge-classifiers/999999", w.researcher).status_code == 404
    assert api.post("/merge-classifiers/999999/activate", w.researcher).status_code == 404

    # candidates recorded by a build that used a trained classifier carry its id and threshold
    job = _job(api, study)
    m, _ = _training_metrics(2)
    assert _record(api, job, study, [_decision("cookie_tin", [(grasps[0]["id"], EYE)], [(grasps[1]["id"], EYE)],
                                               m, 0.5)], classifier_id=row_id) == 1
    recorded = api.get(f"/merges?job_id={job}", w.researcher).json()["items"][0]
    assert recorded["classifier_id"] == row_id and recorded["accept_threshold"] == pytest.approx(detail["accept_threshold"])
    # a decision that says which threshold decided it (the builder's do: upright and free trees differ) keeps it
    job = _job(api, study)
    assert _record(api, job, study, [_decision("cookie_tin", [(grasps[0]["id"], EYE)], [(grasps[1]["id"], EYE)],
                                               m, 0.5, accept_threshold=0.77)], classifier_id=None) == 1
    assert api.get(f"/merges?job_id={job}", w.researcher).json()["items"][0]["accept_threshold"] == pytest.approx(0.77)


def test_only_upright_verdicts_retrain_the_upright_classifier(api: Api, world: tuple[World, str, list[dict]]) -> None:
    """Each candidate keeps the kind of registration it was decided on; verdicts on six-degree-of-
    freedom pairs (views without an up direction) are left out of retraining, and counted."""
    w, _, grasps = world
    g = [x["id"] for x in grasps]
    study = w.study["id"]
    job = _job(api, study)
    rows = [_training_metrics(k) for k in (0, 4, 8)]
    kinds = ["upright", "ransac+colored_icp", None]  # the builder's Registration.method; None: an older decision
    decisions = [_decision("cookie_tin", [(g[k], EYE)], [(g[k + 1], EYE)], m, 0.5,
                           **({"registration": kind} if kind else {})) for k, ((m, _), kind) in enumerate(zip(rows, kinds))]
    assert _record(api, job, study, decisions) == 3
    items = sorted(api.get(f"/merges?job_id={job}&order=newest", w.researcher).json()["items"], key=lambda c: c["id"])
    assert [c["registration"] for c in items] == ["upright", "free", None]
    assert api.get("/merges?registration=free", w.researcher).json()["total"] == 1
    assert api.get("/merges?registration=upright", w.researcher).json()["total"] == 2  # older ones count as upright
    assert api.get("/merges?registration=sideways", w.researcher).status_code == 422

    # only the free pair judged: nothing to retrain the upright tree on, and the 409 says why
    assert api.put(f"/merges/{items[1]['id']}/verdict", w.researcher, json={"merge": True}).status_code == 200
    refused = api.post("/merge-classifiers", w.researcher, json={"study_id": study})
    assert refused.status_code == 409 and "six degrees of freedom" in refused.json()["detail"]

    for candidate, (_, label) in zip((items[0], items[2]), (rows[0], rows[2])):
        assert api.put(f"/merges/{candidate['id']}/verdict", w.researcher, json={"merge": bool(label)}).status_code == 200
    result = _train_in_process(api, {"study_id": study, "max_fpr": 0.03, "activate": False}, w.researcher)["result"]
    assert result["new_verdicts"] == 2 and result["free_registration_verdicts"] == 1
    assert result["n_pairs"] == len(DEFAULT.training_set["y"]) + 2
    with api.session() as db:
        model = merges.load_classifier(BlobStore(api.settings.blob_root), db.get(MergeClassifierRow, result["classifier_id"]))
    # folds by object, the verdicts grouped under their candidates' label
    assert model.cv["grouped_by"] == "object" and model.provenance["verdict_candidate_ids"] == [items[0]["id"], items[2]["id"]]
    assert model.training_set["groups"] == DEFAULT.training_set["groups"] + ["cookie_tin", "cookie_tin"]


# --- end to end: a real Celery worker on Redis and PostgreSQL ----------------------------------------

@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
def test_retrain_from_verdicts_with_a_real_worker(worker_api: Api) -> None:
    from worker.merge_tasks import load_active_classifier

    api = worker_api
    w, _, _ = live_world(api)
    grasps = _grasps(api, w)
    ids = _judge_training_pairs(api, w, grasps, 20, w.study["id"])
    assert api.get("/merges?verdict=judged", w.researcher).json()["total"] == 20

    started = api.post("/merge-classifiers", w.researcher, json={"study_id": w.study["id"]})
    assert started.status_code == 202, started.text
    assert started.json()["kind"] == "merge_training" and started.json()["params"]["max_fpr"] == 0.03
    job = wait_for_job(api, w.researcher, started.json()["id"])
    assert job["status"] == "succeeded", job
    result = job["result"]
    assert result["n_verdicts"] == 20 and result["n_pairs"] == len(DEFAULT.training_set["y"]) + 20
    assert result["activated"] == (result["fpr"] <= 0.03) and job["progress"] == 1.0 and "cv accuracy" in job["message"]
    detail = api.get(f"/merge-classifiers/{result['classifier_id']}", w.researcher).json()
    assert detail["cv"]["accuracy"] == result["accuracy"] and detail["cv"]["n"] == result["n_pairs"]
    assert detail["active"] == result["activated"] and detail["tree"].count("->") >= 2
    with api.session() as db:
        row = db.get(MergeClassifierRow, result["classifier_id"])
        assert row.job_id == job["id"] and row.created_by == api.get("/users/me", w.researcher).json()["id"]
        model, active_id = load_active_classifier(db, BlobStore(api.settings.blob_root))
        candidates = db.query(MergeCandidate).count()
    assert candidates == 20 and model.provenance["verdict_candidate_ids"] == ids
    assert active_id == (result["classifier_id"] if result["activated"] else None)

    # asked not to activate: stored, inactive, and the job says why
    again = wait_for_job(api, w.researcher, api.post("/merge-classifiers", w.researcher,
                                                     json={"study_id": w.study["id"], "activate": False}).json()["id"])
    assert again["status"] == "succeeded" and not again["result"]["activated"]
    assert "activate=false" in again["result"]["not_activated_because"]
    listing = api.get("/merge-classifiers", w.researcher).json()
    assert [c["id"] for c in listing["items"]] == [again["result"]["classifier_id"], result["classifier_id"]]
    assert listing["active_id"] == active_id


def test_participant_cannot_judge(api: Api, world: tuple[World, str, list[dict]]) -> None:
    """A second participant (not the session's) is refused like the first: merges are staff-only."""
    w, _, grasps = world
    job = _job(api, w.study["id"])
    m, _ = _training_metrics(3)
    _record(api, job, w.study["id"], [_decision("cookie_tin", [(grasps[0]["id"], EYE)], [(grasps[1]["id"], EYE)], m, 0.4)])
    other = register(api, "other@example.org")
    cid = api.get("/merges", w.researcher).json()["items"][0]["id"]
    assert api.put(f"/merges/{cid}/verdict", other, json={"merge": True}).status_code == 403
    assert api.get(f"/merges/{cid}", w.researcher).json()["verdict"] is None
