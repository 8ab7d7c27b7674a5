"""Uploads are parsed in the web process by the perception library's NumPy reader, checked here
against Open3D's own reader on real files from PCL and Open3D; and the blob store they land in."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from backend.core.blobstore import BlobCorrupt, BlobStore
from tests.conftest import REALDATA
from worker.perception.io import read_cloud


@pytest.mark.parametrize("name", ["milk_color.pcd", "milk_cartoon_all_small_clorox.pcd", "bun0.pcd",
                                  "cloud_bin_0.pcd", "frag_115.ply"])
def test_real_files_parse_like_open3d(name: str) -> None:
    import open3d as o3d

    ours = read_cloud((REALDATA / name).read_bytes(), name=name)
    finite = np.isfinite(ours.points).all(axis=1)
    theirs = o3d.io.read_point_cloud(str(REALDATA / name), remove_nan_points=True, remove_infinite_points=True)
    reference = np.asarray(theirs.points)
    assert int(finite.sum()) == len(reference)
    np.testing.assert_allclose(ours.points[finite], reference, atol=1e-6)
    if theirs.has_colors():
        assert ours.colors is not None
        np.testing.assert_allclose(ours.colors[finite], np.asarray(theirs.colors), atol=1 / 255 + 1e-6)
    else:
        assert ours.colors is None


def test_the_web_process_never_loads_open3d_or_pybullet() -> None:
    code = ("import sys; from backend.main import create_app; from backend.core.config import Settings; "
            "import tempfile; create_app(Settings(data_dir=tempfile.mkdtemp()), run_reaper=False); "
            "from backend.services.grasps import validate_cloud; "
            f"validate_cloud(open({str(REALDATA / 'milk_color.pcd')!r}, 'rb').read(), 'milk.pcd', Settings()); "
            "print(sorted(m for m in ('open3d', 'pybullet', 'sklearn') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_blob_store_is_content_addressed_and_verifies(tmp_path: Path) -> None:
    store = BlobStore(tmp_path)
    digest = store.put(b"point cloud bytes")
    assert digest == hashlib.sha256(b"point cloud bytes").hexdigest()
    assert store.put(b"point cloud bytes") == digest
    assert store.get(digest) == b"point cloud bytes"
    store.path_for(digest).write_bytes(b"tampered")
    with pytest.raises(BlobCorrupt):
        store.get(digest)
    with pytest.raises(ValueError):
        store.path_for("../../etc/passwd")


def test_blob_store_concurrent_writers_leave_one_whole_file(tmp_path: Path) -> None:
    store = BlobStore(tmp_path)
    payload = np.random.default_rng(0).bytes(2_000_000)
    threads = [threading.Thread(target=store.put, args=(payload,)) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    digest = hashlib.sha256(payload).hexdigest()
    assert store.get(digest) == payload
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] == [digest]  # no temp files left behind
