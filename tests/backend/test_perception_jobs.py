"""Model builds, recognition and evaluation through the REST API, run by a real Celery worker on Redis."""

from __future__ import annotations

import csv
import os
import shutil
from pathlib import Path

import pytest

from backend.core.blobstore import BlobStore
from backend.services import datasets
from tests.backend.conftest import Api, make_world, running_worker, wait_for_job
from tests.conftest import REALDATA
from worker.perception.io import read_cloud

pytestmark = pytest.mark.slow
MOSD = REALDATA / "mosd_dev"
OBJECTS = ("cookie_tin", "pringles_can", "white_bowl")
TRAIN_VIEWS = 4  # per object: enough for merged models (6 view pairs each), small enough to build in seconds


def _split(tmp_path: Path, objects: tuple[str, ...] = OBJECTS, views: int = TRAIN_VIEWS) -> tuple[Path, dict[str, Path]]:
    """The chosen objects' views minus one held out per object, as a dataset folder."""
    rows = list(csv.DictReader((MOSD / "manifest.csv").open()))
    train_dir = tmp_path / "train"
    (train_dir / "clouds").mkdir(parents=True)
    held_out: dict[str, Path] = {}
    kept = []
    for row in rows:
        if row["label"] not in objects:
            continue
        if row["label"] not in held_out:
            held_out[row["label"]] = MOSD / row["cloud"]
            continue
        if sum(r["label"] == row["label"] for r in kept) >= views:
            continue
        shutil.copy(MOSD / row["cloud"], train_dir / row["cloud"])
        kept.append(row)
    with (train_dir / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["cloud", "label"])
        writer.writeheader()
        writer.writerows({"cloud": r["cloud"], "label": r["label"]} for r in kept)
    return train_dir, held_out


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
def test_build_models_then_recognise_held_out_views(worker_api: Api, tmp_path: Path) -> None:
    api = worker_api
    w = make_world(api)
    train_dir, held_out = _split(tmp_path)
    with api.session() as db:
        report = datasets.import_folder(db, BlobStore(api.settings.blob_root), train_dir, api.settings, w.study["id"])
        db.commit()
    assert report.imported == len(OBJECTS) * TRAIN_VIEWS and not report.problems

    no_models = api.client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {w.researcher}"},
                                files={"cloud": ("q.pcd", held_out["cookie_tin"].read_bytes())})
    assert no_models.status_code == 409 and "no models" in no_models.json()["detail"]

    started = api.post("/model-builds", w.researcher, json={"study_id": w.study["id"], "mode": "full"})
    assert started.status_code == 202, started.text
    job = wait_for_job(api, w.researcher, started.json()["id"])
    assert job["status"] == "succeeded", job
    assert job["result"]["objects"] == 3 and job["result"]["new_views"] == report.imported
    models = api.get(f"/models?study_id={w.study['id']}", w.researcher).json()
    assert {m["label"] for m in models} == set(OBJECTS)
    assert sum(len(m["views"]) for m in models) == report.imported
    ply = read_cloud(api.get(f"/models/{models[0]['id']}/cloud.ply", w.researcher).content)
    assert len(ply) == models[0]["points"] and ply.colors is not None
    # the pair tests worth a verdict (merges made, uncertain ones, a sample) are candidate merges to
    # judge, with what rebuilds them
    assert 0 < job["result"]["merge_candidates"] <= job["result"]["pairs_tested"]
    assert job["result"]["merge_candidates"] >= job["result"]["merges"]
    candidates = api.get(f"/merges?job_id={job['id']}&limit=200", w.researcher).json()
    assert candidates["total"] == job["result"]["merge_candidates"]
    merge = candidates["items"][0]
    assert merge["label"] in OBJECTS and merge["verdict"] is None
    assert read_cloud(api.get(f"/merges/{merge['id']}/cloud.ply", w.researcher).content).colors is not None

    for label, path in held_out.items():
        response = api.client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {w.researcher}"},
                                   files={"cloud": (path.name, path.read_bytes())},
                                   data={"study_id": str(w.study["id"])})
        assert response.status_code == 200, response.text
        answer = response.json()
        assert answer["label"] == label, (label, answer["label"], answer["candidates"][:3])
        assert answer["model_id"] in {m["id"] for m in models} and answer["ms"] > 0

    # an object with no model resembles none of them: "unknown", with why; closed set: the nearest model
    stranger = (MOSD / "clouds" / "teekanne_tea_box_03.pcd").read_bytes()
    for open_set, expected in (("true", {"unknown"}), ("false", set(OBJECTS))):
        response = api.client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {w.researcher}"},
                                   files={"cloud": ("tea.pcd", stranger)},
                                   data={"study_id": str(w.study["id"]), "open_set": open_set})
        assert response.status_code == 200 and response.json()["label"] in expected, response.text
    unknown = api.client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {w.researcher}"},
                              files={"cloud": ("tea.pcd", stranger)}, data={"study_id": str(w.study["id"])}).json()
    assert "resembles no model" in unknown["reason"] and unknown["model_id"] is None and unknown["grasps"] == []

    scene = api.client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {w.researcher}"},
                            files={"cloud": ("scene.pcd", (REALDATA / "milk_cartoon_all_small_clorox.pcd").read_bytes())},
                            data={"study_id": str(w.study["id"]), "segment": "true"})
    assert scene.status_code == 200, scene.text
    objects = scene.json()["objects"]
    assert objects and all(len(o["centroid"]) == 3 and o["label"] in set(OBJECTS) | {"unknown"} for o in objects)

    garbage = api.client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {w.researcher}"},
                              files={"cloud": ("q.pcd", b"VERSION 0.7\nFIELDS x y z\n")})
    assert garbage.status_code == 422 and garbage.json()["detail"].startswith("cloud:")

    # a second build retires the first models in the same transaction that adds the new ones
    again = wait_for_job(api, w.researcher, api.post("/model-builds", w.researcher,
                                              json={"study_id": w.study["id"], "mode": "full"}).json()["id"])
    assert again["status"] == "succeeded"
    active = api.get(f"/models?study_id={w.study['id']}", w.researcher).json()
    retired = api.get(f"/models?study_id={w.study['id']}&include_retired=true", w.researcher).json()
    assert {m["id"] for m in active}.isdisjoint({m["id"] for m in models})
    assert len(retired) == len(active) + len(models)

    # the paper's protocol on the same grasps, as a job
    evaluation = api.post("/evaluations", w.researcher, json={"study_id": w.study["id"], "iterations": 1, "seed": 1})
    assert evaluation.status_code == 202
    wait_for_job(api, w.researcher, evaluation.json()["id"])
    done = api.get(f"/evaluations/{evaluation.json()['id']}", w.researcher).json()
    assert done["status"] == "succeeded", done
    assert 0.0 <= done["result"]["accuracy_mean"] <= 1.0 and len(done["result"]["iterations"]) == 1
    assert done["result"]["confusion"]["labels"] == sorted(OBJECTS) and "recognize_ms_p95" in done["result"]["timing"]
    # half of each object's records tested, none left out
    assert done["result"]["left_out"] == [] and done["result"]["test_views"] == len(OBJECTS) * TRAIN_VIEWS // 2
    assert f"over {len(OBJECTS) * TRAIN_VIEWS // 2} test records of {len(OBJECTS)} objects" in done["message"]
    assert api.get(f"/evaluations/{started.json()['id']}", w.researcher).status_code == 404  # a build, not an evaluation

    # new views of every object merge into the active models, one task per object; an object whose
    # model cannot be read (its blob damaged) fails alone and keeps its models, the others build
    _corrupt_a_model_blob(api, active[0])
    new_dir = tmp_path / "new"
    (new_dir / "clouds").mkdir(parents=True)
    with (new_dir / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["cloud", "label"])
        writer.writeheader()
        for label, path in held_out.items():
            shutil.copy(path, new_dir / "clouds" / path.name)
            writer.writerow({"cloud": f"clouds/{path.name}", "label": label})
    with api.session() as db:
        datasets.import_folder(db, BlobStore(api.settings.blob_root), new_dir, api.settings, w.study["id"])
        db.commit()
    partial = wait_for_job(api, w.researcher, api.post("/model-builds", w.researcher,
                                                json={"study_id": w.study["id"]}).json()["id"])
    assert partial["status"] == "succeeded", partial
    broken = active[0]["label"]
    failures = [s for s in partial["result"]["skipped"] if s["view"] == f"label {broken}"]
    assert len(failures) == 1 and "corrupt" in failures[0]["reason"], partial["result"]["skipped"]
    assert partial["result"]["objects"] == len(OBJECTS) - 1 and f"1 of {len(OBJECTS)} objects failed" in partial["message"]
    after = api.get(f"/models?study_id={w.study['id']}", w.researcher).json()
    assert {m["id"] for m in after if m["label"] == broken} == {m["id"] for m in active if m["label"] == broken}
    for label in set(OBJECTS) - {broken}:
        views = [v["view_id"] for m in after if m["label"] == label for v in m["views"]]
        assert len(views) == TRAIN_VIEWS + 1, (label, views)  # the old views and the new one


def test_jobs_are_researcher_only_and_validated(api: Api) -> None:
    w = make_world(api)
    from tests.backend.conftest import register

    p = register(api)
    assert api.post("/model-builds", p, json={}).status_code == 403
    assert api.post("/model-builds", w.researcher, json={"study_id": 424242}).status_code == 404
    assert api.post("/model-builds", w.researcher, json={"mode": "sometimes"}).status_code == 422
    assert api.post("/evaluations", w.researcher, json={"study_id": w.study["id"], "iterations": 0}).status_code == 422
    assert api.get("/jobs/77", w.researcher).status_code == 404
    assert api.get("/models", p).status_code == 403  # models are staff data: their studies' or global ones


def _corrupt_a_model_blob(api: Api, model: dict) -> None:
    from backend.models import ObjectModelRow

    with api.session() as db:
        sha = db.get(ObjectModelRow, model["id"]).blob_sha256
    BlobStore(api.settings.blob_root).path_for(sha).write_bytes(b"not a model any more")


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_build_fans_out_on_the_embedded_transport(api: Api, database_url: str, tmp_path: Path) -> None:
    """``crowdgrasp serve``'s default: SQLite broker and results, one worker running one task at a time.
    The per-object tasks and the chord that stores them must still complete there."""
    env = {k: v for k, v in os.environ.items() if k not in ("CROWDGRASP_BROKER_URL", "CROWDGRASP_RESULT_BACKEND")}
    env |= {"CROWDGRASP_DATA_DIR": str(api.settings.data_dir), "CROWDGRASP_DATABASE_URL": database_url}
    w = make_world(api)
    train_dir, _ = _split(tmp_path, OBJECTS[:2], 3)
    with api.session() as db:
        datasets.import_folder(db, BlobStore(api.settings.blob_root), train_dir, api.settings, w.study["id"])
        db.commit()
    with running_worker(api, env):
        job = wait_for_job(api, w.researcher, api.post("/model-builds", w.researcher,
                                                json={"study_id": w.study["id"], "mode": "full"}).json()["id"])
    assert job["status"] == "succeeded", job
    assert job["result"]["objects"] == 2 and job["result"]["new_views"] == 6
    assert {m["label"] for m in api.get(f"/models?study_id={w.study['id']}", w.researcher).json()} == set(OBJECTS[:2])


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
def test_grasp_records_that_know_up_are_built_upright(worker_api: Api, tmp_path: Path) -> None:
    """Rendered views imported with their camera poses (as a robot's grasp records know which way is
    up) are registered upright by a real worker: every candidate says so, and every model's views
    share one up direction."""
    import numpy as np

    from backend.models import Grasp
    from worker.render import render_dataset

    api = worker_api
    w = make_world(api)
    render_dataset(tmp_path / "rendered", ["plastic_apple", "blue_cup"], 5, seed=7, progress=False)
    with api.session() as db:
        report = datasets.import_folder(db, BlobStore(api.settings.blob_root), tmp_path / "rendered", api.settings,
                                        w.study["id"])
        db.commit()
        ups = {str(g.id): datasets.grasp_up(g) for g in db.query(Grasp).filter(Grasp.study_id == w.study["id"])}
    assert report.imported == 10 and all(u is not None for u in ups.values())
    job = wait_for_job(api, w.researcher, api.post("/model-builds", w.researcher,
                                                   json={"study_id": w.study["id"], "mode": "full"}).json()["id"])
    assert job["status"] == "succeeded", job
    candidates = api.get(f"/merges?job_id={job['id']}&limit=500", w.researcher).json()
    # the pair tests kept for review (worker.merge_tasks.review_selection): at least the merges made
    assert candidates["total"] == job["result"]["merge_candidates"] >= job["result"]["merges"] > 0
    assert {c["registration"] for c in candidates["items"]} == {"upright"}
    assert api.get(f"/merges?job_id={job['id']}&registration=free", w.researcher).json()["total"] == 0
    models = api.get(f"/models?study_id={w.study['id']}", w.researcher).json()
    assert sum(len(m["views"]) for m in models) == 10 and job["result"]["merges"] > 0
    for model in models:
        model_ups = [np.asarray(v["transform"])[:3, :3] @ ups[v["view_id"]] for v in model["views"]]
        for up in model_ups[1:]:  # a yaw and a translation never tilt a view's up direction
            assert float(np.dot(up, model_ups[0])) > np.cos(np.radians(1.0)), (model["label"], model_ups)


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
def test_a_recognition_answers_planned_grasps_ready_to_execute(worker_api: Api, tmp_path: Path) -> None:
    """Records with gripper poses built into models by a real worker: ``POST /recognitions`` answers
    each grasp with its pre-grasp, approach, opening, rest pose and statistics, and says why grasps
    were kept or dropped and which corrections it skipped without a support plane."""
    import json

    import numpy as np

    api = worker_api
    w = make_world(api)
    train_dir, held_out = _split(tmp_path, OBJECTS[:1], views=3)
    rows = list(csv.DictReader((train_dir / "manifest.csv").open()))
    for row in rows:  # a grasp at each view's centroid, approaching along the cloud's x axis
        centre = read_cloud((train_dir / row["cloud"]).read_bytes()).points.mean(axis=0)
        row["grasp_pose"] = json.dumps({"frame": "base_link", "position": [float(v) for v in centre],
                                        "orientation": [0.0, 0.0, 0.0, 1.0]})
    with (train_dir / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["cloud", "label", "grasp_pose"])
        writer.writeheader()
        writer.writerows(rows)
    with api.session() as db:
        datasets.import_folder(db, BlobStore(api.settings.blob_root), train_dir, api.settings, w.study["id"])
        db.commit()
    job = wait_for_job(api, w.researcher, api.post("/model-builds", w.researcher,
                                                   json={"study_id": w.study["id"], "mode": "full"}).json()["id"])
    assert job["status"] == "succeeded", job
    query = held_out[OBJECTS[0]].read_bytes()
    low = float(read_cloud(query).points[:, 2].min())

    def recognise(**form: str) -> dict:
        response = api.client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {w.researcher}"},
                                   files={"cloud": ("q.pcd", query)}, data={"study_id": str(w.study["id"]), **form})
        assert response.status_code == 200, response.text
        return response.json()

    planned = recognise(support_plane=f"0 0 1 {-(low - 0.5):.4f}")  # a plane half a metre behind the cloud
    assert planned["label"] == OBJECTS[0] and planned["grasps"], planned
    planning = planned["grasp_planning"]
    assert planning["planned"] and planning["skipped_corrections"] == [] and planning["support_plane"]["normal"] == [0, 0, 1]
    assert len(planning["grasps"]) >= len(planned["grasps"]) and all(g["why"] for g in planning["grasps"])
    for grasp in planned["grasps"]:
        pose = np.asarray(grasp["pose"])
        assert np.allclose(grasp["pregrasp"]["position"], pose[:3, 3] - 0.1 * pose[:3, 0])
        assert np.allclose(grasp["approach"], pose[:3, 0]) and grasp["opening_m"] == 0.09
        assert str(grasp["rest_pose"]["model_id"]) == str(grasp["model_id"])
        assert grasp["attempts"] >= 1 and 0 <= grasp["success_rate"] <= 1 and grasp["grasp_id"]
    without = recognise()
    assert without["grasp_planning"]["support_plane"] is None
    assert "raised clear of the support plane" in without["grasp_planning"]["skipped_corrections"]
    raw = recognise(plan="false")
    assert raw["grasp_planning"]["planned"] is False and raw["grasps"][0]["pregrasp"] is None
    bad = api.client.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {w.researcher}"},
                          files={"cloud": ("q.pcd", query)}, data={"support_plane": "the table"})
    assert bad.status_code == 422 and "support_plane" in bad.json()["detail"]
