"""Issue 19, parts 5 and 6, through REST: hostile clouds answer 422 at once and leave nothing behind;
a recognition's cloud is kept only while its worker reads it; a guest's upload volume is bounded."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from backend.core.blobstore import UploadStore
from backend.core.replies import send_reply
from backend.main import create_app
from backend.models import ObjectModelRow
from backend.services import datasets
from backend.services.errors import ServiceError
from tests.backend.conftest import Api, table_counts
from tests.backend.test_grasps import live_world, metadata, upload
from tests.conftest import REALDATA
from tests.worker.test_io_fuzz import hostile_pcd_bomb, hostile_ply_faces

#: A refusal is parsing a header: well under this, even on a busy machine (the test client included).
# CPU seconds of this process (the app serves from a thread of it): a bound a busy machine does not
# stretch, as a wall-clock one would; the benchmark (backend.bench_hostile) gives the answer times
REFUSAL_CPU_SECONDS = 1.0
HOSTILE = [("faces.ply", hostile_ply_faces(), "2000000 items of 'face'"),
           ("bomb.pcd", hostile_pcd_bomb(), "6250000 points")]


def _stored_files(api: Api) -> list[Path]:
    """Every file under the blob store, recognition uploads included."""
    root = api.settings.blob_root
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []


def _guest(api: Api) -> str:
    response = api.post("/auth/guest")
    assert response.status_code == 201, response.text
    api.client.cookies.clear()
    return response.json()["access_token"]


def _recognise(api: Api, token: str, name: str, data: bytes):  # noqa: ANN202
    return api.post("/recognitions", token, files={"cloud": (name, data, "application/octet-stream")})


def _with_a_model(api: Api) -> None:
    with api.session() as db:
        db.add(ObjectModelRow(label="mug", blob_sha256="0" * 64, points=10, views=[], grasps=[], active=True))
        db.commit()


@pytest.mark.parametrize("name, data, words", HOSTILE, ids=[name for name, _, _ in HOSTILE])
def test_hostile_recognition_uploads_answer_422_at_once_and_store_nothing(api: Api, name: str, data: bytes,
                                                                          words: str) -> None:
    token = _guest(api)
    _with_a_model(api)  # so that only the cloud can refuse it
    t0 = time.process_time()
    response = _recognise(api, token, name, data)
    assert time.process_time() - t0 < REFUSAL_CPU_SECONDS
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert detail.startswith(f"cloud: {name}:") and words in detail, detail
    assert _stored_files(api) == []


@pytest.mark.parametrize("name, data, words", HOSTILE, ids=[name for name, _, _ in HOSTILE])
def test_hostile_grasp_uploads_answer_422_at_once_and_store_nothing(api: Api, name: str, data: bytes, words: str) -> None:
    w, _, _ = live_world(api)
    before = table_counts(api)
    t0 = time.process_time()
    response = upload(api, w.robot["token"], data, metadata(), filename=name)
    assert time.process_time() - t0 < REFUSAL_CPU_SECONDS
    assert response.status_code == 422 and words in response.json()["detail"], response.text
    assert table_counts(api) == before and _stored_files(api) == []


def test_a_hostile_dataset_import_names_the_file_and_stores_nothing(api: Api, tmp_path: Path) -> None:
    folder = tmp_path / "dataset"
    (folder / "clouds").mkdir(parents=True)
    (folder / "clouds" / "good.pcd").write_bytes((REALDATA / "milk_color.pcd").read_bytes())
    for name, data, _ in HOSTILE:
        (folder / "clouds" / name).write_bytes(data)
    (folder / "manifest.csv").write_text("cloud,label\nclouds/good.pcd,milk\nclouds/faces.ply,mug\nclouds/bomb.pcd,mug\n")
    before = table_counts(api)
    t0 = time.process_time()
    with api.session() as db:
        report = datasets.import_folder(db, api.app.state.blobs, folder, api.settings)  # type: ignore[attr-defined]
        db.rollback()
    assert time.process_time() - t0 < 2 * REFUSAL_CPU_SECONDS
    assert report.imported == 0 and len(report.problems) == 2, report.problems
    assert "line 3: clouds/faces.ply" in report.problems[0] and "items of 'face'" in report.problems[0]
    assert "line 4: clouds/bomb.pcd" in report.problems[1] and "6250000 points" in report.problems[1]
    assert table_counts(api) == before and _stored_files(api) == []


def test_dataset_manifests_and_files_are_bounded_before_they_are_read(api: Api, tmp_path: Path) -> None:
    folder = tmp_path / "dataset"
    (folder / "clouds").mkdir(parents=True)
    (folder / "clouds" / "big.pcd").write_bytes(b"VERSION 0.7\n" + bytes(4096))
    (folder / "manifest.csv").write_text("cloud,label\n" + "clouds/big.pcd,mug\n" * 5)
    api.settings.max_dataset_rows = 3
    with api.session() as db, pytest.raises(ServiceError) as refused:
        datasets.import_folder(db, api.app.state.blobs, folder, api.settings)  # type: ignore[attr-defined]
    assert refused.value.status_code == 422 and "at most 3 are read" in refused.value.detail
    api.settings.max_dataset_rows, api.settings.max_upload_bytes = 100, 1024
    with api.session() as db:
        report = datasets.import_folder(db, api.app.state.blobs, folder, api.settings)  # type: ignore[attr-defined]
    assert report.problems[0].endswith("clouds/big.pcd is 4.0 KiB; clouds of at most 1 KiB are imported")


def test_a_recognition_refused_for_no_models_stores_nothing(api: Api) -> None:
    token = _guest(api)
    for _ in range(2):
        response = _recognise(api, token, "milk.pcd", (REALDATA / "milk_color.pcd").read_bytes())
        assert response.status_code == 409 and "no models" in response.json()["detail"], response.text
    assert _stored_files(api) == []


class _FakeWorker:
    """Stands in for Celery and the worker: reads the upload as the worker does, then answers."""

    def __init__(self, api: Api, answer: dict[str, Any] | None) -> None:
        self.uploads = UploadStore(api.settings.upload_root)
        self.answer = answer
        self.seen: list[bytes] = []

    def send_task(self, name: str, task_id: str, args: list[Any], **_: object) -> None:
        digest, _, params = args
        self.seen.append(self.uploads.get(params["upload"], digest))  # there while the worker reads it
        if self.answer is not None:
            threading.Thread(target=send_reply, args=(params["reply_to"], task_id, self.answer)).start()


@pytest.mark.parametrize("answer, status", [({"label": "mug", "ms": 1.0}, 200),
                                            ({"error": "x: all 10 points are NaN", "status_code": 422}, 422),
                                            (None, 503)])  # None: no worker answers within the timeout
def test_a_recognition_cloud_is_deleted_once_answered_whatever_the_answer(
        api: Api, monkeypatch: pytest.MonkeyPatch, answer: dict[str, Any] | None, status: int) -> None:
    token = _guest(api)
    _with_a_model(api)
    api.settings.recognition_timeout_seconds = 1.0
    worker = _FakeWorker(api, answer)
    monkeypatch.setattr("backend.api.routes.perception.get_celery", lambda settings: worker)
    data = (REALDATA / "milk_color.pcd").read_bytes()
    response = _recognise(api, token, "milk.pcd", data)
    assert response.status_code == status, response.text
    assert worker.seen == [data]
    assert _stored_files(api) == []  # neither the upload nor a blob is left


def test_uploads_left_by_a_dead_process_are_swept(tmp_path: Path) -> None:
    store = UploadStore(tmp_path)
    store.put("0f" * 16, b"cloud")
    assert store.sweep(older_than_s=3600) == 0 and store.keys() == ["0f" * 16]
    assert store.sweep(older_than_s=-1) == 1 and store.keys() == []


def test_a_guests_upload_volume_is_bounded_in_words(api: Api) -> None:
    data = (REALDATA / "milk_color.pcd").read_bytes()  # 143 KiB
    api.settings.guest_upload_max_bytes = 3 * len(data)
    guest = _guest(api)
    for _ in range(3):  # refused or not (no models here), every upload counts
        assert _recognise(api, guest, "milk.pcd", data).status_code == 409
    refused = _recognise(api, guest, "milk.pcd", data)
    assert refused.status_code == 403, refused.text
    assert refused.json()["detail"] == ("guest accounts may upload at most 428 KiB of clouds in all; this one (143 KiB) "
                                        "would bring yours to 571 KiB. Register an account to upload more.")
    assert _recognise(api, _guest(api), "milk.pcd", data).status_code == 409  # another guest has its own tally
    # the tally is the account's, not the process's: another API process (or a restart) refuses it too
    with TestClient(create_app(api.settings, run_reaper=False)) as other_process:
        again = other_process.post("/api/v1/recognitions", headers={"Authorization": f"Bearer {guest}"},
                                   files={"cloud": ("milk.pcd", data, "application/octet-stream")})
        assert again.status_code == 403 and "at most 428 KiB" in again.json()["detail"], again.text
    registered = api.post("/auth/register", json={"email": "r@example.org", "password": "participant-pw"})
    api.client.cookies.clear()
    for _ in range(4):  # registered accounts are not bounded
        assert _recognise(api, registered.json()["access_token"], "milk.pcd", data).status_code == 409


@pytest.mark.slow
def test_the_hostile_upload_benchmark_runs(capsys: pytest.CaptureFixture[str]) -> None:
    from backend import bench_hostile

    assert bench_hostile.main(["--seconds", "1", "--rounds", "1", "--burst", "4", "--readers", "2"]) == 0
    out = capsys.readouterr().out
    assert "reads alone" in out and "hostile {422: " in out and "files left in the blob store: 0" in out


def test_the_worker_reads_the_request_s_upload_and_checks_it(tmp_path: Path) -> None:
    import hashlib

    from backend.core.blobstore import BlobCorrupt, BlobStore
    from backend.core.config import Settings
    from worker.tasks import _query_cloud

    settings = Settings(data_dir=tmp_path)
    data = (REALDATA / "milk_color.pcd").read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    UploadStore(settings.upload_root).put("ab" * 16, data)
    blobs = BlobStore(settings.blob_root)
    assert _query_cloud(settings, blobs, digest, "ab" * 16) == data
    with pytest.raises(BlobCorrupt):
        _query_cloud(settings, blobs, "0" * 64, "ab" * 16)
    UploadStore(settings.upload_root).delete("ab" * 16)
    with pytest.raises(FileNotFoundError):  # answered already: recognize_stored says 410 to nobody
        _query_cloud(settings, blobs, digest, "ab" * 16)
