"""Grasp records: upload by robot token, stored whole or not at all, read back byte for byte."""

from __future__ import annotations

import hashlib
import json
from datetime import timedelta
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient

from backend.main import create_app
from tests.backend.conftest import Api, live_slot, make_settings, make_world, now, register, table_counts
from tests.conftest import REALDATA
from worker.perception.cloud import Cloud
from worker.perception.io import pcd_bytes as write_pcd
from worker.perception.io import ply_bytes as write_ply
from worker.perception.io import read_cloud


def small_cloud(n: int = 200, scale: float = 0.05, seed: int = 0) -> Cloud:
    rng = np.random.default_rng(seed)
    return Cloud(rng.normal(0, scale, (n, 3)) + [0.6, 0.0, 0.75], rng.integers(0, 256, (n, 3)) / 255.0)


def metadata(**overrides: object) -> dict:
    body = {
        "captured_at": now().isoformat(),
        "raw_label": None,
        "sensor_frame": "head_mount_kinect_rgb_optical_frame",
        "camera_pose": {"frame": "base_link", "position": [0.0, 0.0, 1.4], "orientation": [0, 0.38, 0, 0.92]},
        "gripper_pose": {"frame": "base_link", "position": [0.6, -0.1, 0.8], "orientation": [0, 0.707, 0, 0.707]},
        "finger_forces": {"left": [[0.0, 0.1], [0.1, 2.5]], "right": [[0.0, 0.2], [0.1, 2.4]]},
        "success": True,
        "lift_height": 0.12,
        "arm": "right",
    }
    body.update(overrides)
    return body


def upload(api: Api, robot_token: str | None, data: bytes, meta: dict | str, filename: str = "cloud.pcd",
           key: str | None = None):  # noqa: ANN201
    headers = {"Idempotency-Key": key} if key else {}
    return api.post("/grasps", robot_token, headers=headers,
                    files={"cloud": (filename, data, "application/octet-stream")},
                    data={"metadata": meta if isinstance(meta, str) else json.dumps(meta)})


def live_world(api: Api):  # noqa: ANN201
    w = make_world(api)
    p = register(api)
    session_id = api.post(f"/appointments/{live_slot(api, w, p)}/begin", p).json()["session_id"]
    return w, p, session_id


def test_upload_real_pcd_and_read_it_back_byte_for_byte(api: Api) -> None:
    w, p, session_id = live_world(api)
    data = (REALDATA / "milk_color.pcd").read_bytes()
    response = upload(api, w.robot["token"], data, metadata(raw_label="milk"), key="k-1")
    assert response.status_code == 201, response.text
    grasp = response.json()
    assert grasp["session_id"] == session_id and grasp["study_id"] == w.study["id"]
    assert grasp["cloud_sha256"] == hashlib.sha256(data).hexdigest()
    assert grasp["cloud_points"] == 13704 and grasp["cloud_has_color"] and grasp["raw_label"] == "milk"
    blob = api.settings.blob_root / grasp["cloud_sha256"][:2] / grasp["cloud_sha256"][2:4] / grasp["cloud_sha256"]
    assert blob.read_bytes() == data
    pcd = api.get(f"/grasps/{grasp['id']}/cloud.pcd", p)
    assert pcd.status_code == 200 and pcd.content == data and pcd.headers["x-content-sha256"] == grasp["cloud_sha256"]
    ply = read_cloud(api.get(f"/grasps/{grasp['id']}/cloud.ply", w.researcher).content)
    assert len(ply) == 13704 and ply.colors is not None
    session = api.get(f"/sessions/{session_id}", p).json()
    assert [g["id"] for g in session["grasps"]] == [grasp["id"]] and session["score"] == api.settings.points_per_grasp


def test_ply_upload_is_served_as_pcd(api: Api) -> None:
    w, p, _ = live_world(api)
    cloud = small_cloud()
    response = upload(api, w.robot["token"], write_ply(cloud), metadata(), filename="view.ply")
    assert response.status_code == 201 and response.json()["cloud_format"] == "ply"
    back = read_cloud(api.get(f"/grasps/{response.json()['id']}/cloud.pcd", p).content)
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-6)
    np.testing.assert_allclose(back.colors, cloud.colors, atol=1e-6)


def test_idempotency_key_prevents_duplicates(api: Api) -> None:
    w, _, _ = live_world(api)
    data = write_pcd(small_cloud())
    first = upload(api, w.robot["token"], data, metadata(), key="same-key")
    second = upload(api, w.robot["token"], data, metadata(), key="same-key")
    assert (first.status_code, second.status_code) == (201, 200)
    assert first.json()["id"] == second.json()["id"]
    assert api.get("/grasps", w.researcher).json()["total"] == 1


def test_bad_clouds_get_specific_errors_and_store_nothing(api: Api) -> None:
    w, _, _ = live_world(api)
    token = w.robot["token"]
    good = write_pcd(small_cloud())
    before = table_counts(api)
    cases = {
        "truncated": (good[: len(good) - 100], "truncated"),
        "garbage": (b"\x00\x01garbage bytes that are no cloud", "unknown point-cloud format"),
        "empty": (b"", "empty file"),
        "wrong header": (b"VERSION 0.7\nFIELDS a b c\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
                         b"POINTS 1\nDATA ascii\n1 2 3\n", "no 'x' field"),
        "millimetres": (write_pcd(small_cloud(scale=50.0)), "millimetres"),
        "single point": (write_pcd(Cloud(np.array([[0.1, 0.2, 0.3]]), None)), "a single point"),
        "all nan": (write_pcd(Cloud(np.full((50, 3), np.nan), None)), "NaN or infinite"),
        "duplicates only": (write_pcd(Cloud(np.tile([[0.1, 0.2, 0.3]], (50, 1)), None)), "duplicate points"),
    }
    unknown = upload(api, token, b"0.1 0.2 0.3\n", metadata(), filename="points.xyz")
    assert unknown.status_code == 422 and "unknown point-cloud format" in unknown.json()["detail"]
    for name, (data, expected) in cases.items():
        response = upload(api, token, data, metadata())
        assert response.status_code == 422, (name, response.text)
        assert expected in response.json()["detail"], (name, response.json())
        assert response.json()["detail"].startswith("cloud:"), name
    assert table_counts(api) == before
    assert not api.settings.blob_root.exists() or not any(p.is_file() for p in api.settings.blob_root.rglob("*"))


def test_bad_metadata_names_the_field(api: Api) -> None:
    w, _, _ = live_world(api)
    data = write_pcd(small_cloud())
    before = table_counts(api)
    not_json = upload(api, w.robot["token"], data, "{oops")
    assert not_json.status_code == 422 and "metadata: not valid JSON" in not_json.json()["detail"]
    missing = metadata()
    del missing["gripper_pose"]
    response = upload(api, w.robot["token"], data, missing)
    assert response.status_code == 422 and "metadata.gripper_pose" in response.json()["detail"]
    nan_pose = metadata(gripper_pose={"frame": "base_link", "position": [0, 0, "NaN"], "orientation": [0, 0, 0, 1]})
    assert upload(api, w.robot["token"], data, nan_pose).status_code == 422
    naive = upload(api, w.robot["token"], data, metadata(captured_at="2026-01-01T10:00:00"))
    assert naive.status_code == 422 and "timezone" in naive.json()["detail"]
    unknown = upload(api, w.robot["token"], data, metadata(colour="blue"))
    assert unknown.status_code == 422 and "metadata.colour" in unknown.json()["detail"]
    assert table_counts(api) == before


def test_grasp_upload_needs_a_robot_token_and_a_live_session(api: Api) -> None:
    w, p, _ = live_world(api)
    data = write_pcd(small_cloud())
    assert upload(api, None, data, metadata()).status_code == 401
    assert upload(api, p, data, metadata()).status_code == 401  # a user token is not a robot token
    assert upload(api, "forged-token", data, metadata()).status_code == 401
    stale = upload(api, w.robot["token"], data, metadata(captured_at=(now() - timedelta(days=1)).isoformat()))
    assert stale.status_code == 409 and "no session was live" in stale.json()["detail"]


def test_records_captured_during_a_session_are_accepted_after_it_ended(api: Api) -> None:
    w, p, session_id = live_world(api)
    captured = now()
    api.post(f"/sessions/{session_id}/end", p)
    late = upload(api, w.robot["token"], write_pcd(small_cloud()), metadata(captured_at=captured.isoformat()))
    assert late.status_code == 201 and late.json()["session_id"] == session_id


def test_oversized_upload_is_413(database_url: str, tmp_path: Path) -> None:
    from tests.backend.conftest import Api as ApiT
    from tests.backend.conftest import _truncate

    _truncate(database_url)
    settings = make_settings(database_url, tmp_path, max_upload_bytes=50_000)
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as client:
        client.cookies.clear()
        api = ApiT(client, settings, app)
        w, _, _ = live_world(api)
        before = table_counts(api)
        big = write_pcd(small_cloud(n=400_000 // 16 * 16))
        response = upload(api, w.robot["token"], big, metadata())
        assert response.status_code == 413 and "limit" in response.json()["detail"]
        assert table_counts(api) == before


def test_label_editing_rules(api: Api) -> None:
    w, p, session_id = live_world(api)
    grasp_id = upload(api, w.robot["token"], write_pcd(small_cloud()), metadata()).json()["id"]
    assert api.patch(f"/grasps/{grasp_id}", p, json={"raw_label": "coffee mug"}).json()["raw_label"] == "coffee mug"
    assert api.patch(f"/grasps/{grasp_id}", p, json={"placement_hit": True}).status_code == 403
    other = register(api, "other@example.org")
    assert api.patch(f"/grasps/{grasp_id}", other, json={"raw_label": "spam"}).status_code == 404  # not theirs: as if it did not exist
    assert api.get(f"/grasps/{grasp_id}", other).status_code == 404
    placed = api.patch(f"/grasps/{grasp_id}", w.robot["token"], json={"placement_section": 3, "placement_hit": True})
    assert placed.status_code == 200 and placed.json()["placement_hit"] is True
    assert api.get(f"/sessions/{session_id}", p).json()["score"] == (
        api.settings.points_per_grasp + api.settings.points_per_placement_hit)
    api.post(f"/sessions/{session_id}/end", p)
    late = api.patch(f"/grasps/{grasp_id}", p, json={"raw_label": "changed my mind"})
    assert late.status_code == 409 and "ended" in late.json()["detail"]
    assert api.get(f"/grasps/{grasp_id}", p).json()["raw_label"] == "coffee mug"
    obj = api.post("/objects", w.researcher, json={"name": "mug", "aliases": ["coffee mug"], "study_id": w.study["id"]}).json()
    assert api.get(f"/grasps/{grasp_id}", w.researcher).json()["object_id"] == obj["id"]  # mapped by alias
    assert api.patch(f"/grasps/{grasp_id}", w.researcher, json={"object_id": 424242}).status_code == 404


def test_new_grasps_are_mapped_onto_objects_by_label(api: Api) -> None:
    w, p, _ = live_world(api)
    obj = api.post("/objects", w.researcher, json={"name": "Blue Cup", "aliases": ["cup", "blue mug"],
                                                   "study_id": w.study["id"]}).json()
    grasp = upload(api, w.robot["token"], write_pcd(small_cloud()), metadata(raw_label="Blue mug")).json()
    assert grasp["object_id"] == obj["id"]
    assert api.post("/objects", w.researcher, json={"name": "Blue Cup", "study_id": w.study["id"]}).status_code == 409


def test_listing_filters_and_visibility(api: Api) -> None:
    w, p, session_id = live_world(api)
    for i, label in enumerate(["cup", "cup", "banana"]):
        upload(api, w.robot["token"], write_pcd(small_cloud(seed=i)), metadata(raw_label=label, success=i != 1))
    everything = api.get("/grasps", w.researcher).json()
    assert everything["total"] == 3
    assert api.get("/grasps?label=CUP", w.researcher).json()["total"] == 2
    assert api.get("/grasps?success=false", w.researcher).json()["total"] == 1
    assert api.get(f"/grasps?session_id={session_id}&limit=1", w.researcher).json()["items"][0]["raw_label"] == "banana"
    assert api.get("/grasps", p).json()["total"] == 3  # their own
    assert api.get("/grasps", register(api, "someone@example.org")).json()["total"] == 0
    assert api.get("/grasps").status_code == 401


def test_wanted_objects_and_bonus_points(api: Api) -> None:
    w, p, session_id = live_world(api)
    assert api.get(f"/studies/{w.study['id']}/wanted", p).json() == []
    for name in ("banana", "cup", "drill", "mug"):
        api.post("/objects", w.researcher, json={"name": name, "study_id": w.study["id"]}).raise_for_status()
    wanted = api.get(f"/studies/{w.study['id']}/wanted", p).json()
    assert [o["name"] for o in wanted] == ["banana", "cup", "drill"]  # all at zero views: the first three
    first = upload(api, w.robot["token"], write_pcd(small_cloud()), metadata(raw_label="cup")).json()
    assert first["bonus_points"] == api.settings.points_wanted_bonus
    wanted = api.get(f"/studies/{w.study['id']}/wanted", p).json()
    assert "cup" not in [o["name"] for o in wanted] and wanted[0]["views"] == 0
    second = upload(api, w.robot["token"], write_pcd(small_cloud(seed=2)), metadata(raw_label="cup")).json()
    assert second["bonus_points"] == 0  # cup is the best covered now
    labelled_later = upload(api, w.robot["token"], write_pcd(small_cloud(seed=3)), metadata()).json()
    assert api.patch(f"/grasps/{labelled_later['id']}", p, json={"raw_label": "mug"}).json()["bonus_points"] == 5
    score = api.get(f"/sessions/{session_id}", p).json()["score"]
    assert score == 3 * api.settings.points_per_grasp + 2 * api.settings.points_wanted_bonus
    assert api.get("/studies/9999/wanted", p).status_code == 404
