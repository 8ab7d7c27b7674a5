"""The web process's NumPy-only PCD/PLY reader, checked against Open3D on real files from PCL and Open3D."""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path

import numpy as np
import pytest

from backend.core.blobstore import BlobCorrupt, BlobStore
from backend.core.cloudfile import Cloud, CloudFormatError, read_cloud, write_pcd, write_ply
from tests.conftest import REALDATA


@pytest.mark.parametrize("name", ["milk_color.pcd", "milk_cartoon_all_small_clorox.pcd", "bun0.pcd",
                                  "cloud_bin_0.pcd", "frag_115.ply"])
def test_real_files_parse_like_open3d(name: str) -> None:
    import open3d as o3d

    ours = read_cloud((REALDATA / name).read_bytes(), name)
    theirs = o3d.io.read_point_cloud(str(REALDATA / name), remove_nan_points=True, remove_infinite_points=True)
    reference = np.asarray(theirs.points)
    assert len(ours) == len(reference)
    np.testing.assert_allclose(ours.points, reference, atol=1e-6)
    if theirs.has_colors():
        assert ours.colors is not None
        np.testing.assert_allclose(ours.colors / 255.0, np.asarray(theirs.colors), atol=1 / 255 + 1e-6)
    else:
        assert ours.colors is None


def test_binary_compressed_is_decoded() -> None:
    cloud = read_cloud((REALDATA / "milk_cartoon_all_small_clorox.pcd").read_bytes())
    assert 200_000 < len(cloud) < 640 * 480  # organised 640×480 with NaNs dropped


def test_truncated_compressed_pcd_is_refused() -> None:
    data = (REALDATA / "milk_cartoon_all_small_clorox.pcd").read_bytes()
    with pytest.raises(CloudFormatError, match="truncated"):
        read_cloud(data[: len(data) // 2])


def test_ascii_pcd_with_packed_float_rgb() -> None:
    rgb_float = np.array([(10 << 16) | (20 << 8) | 30], dtype="<u4").view("<f4")[0]
    text = ("VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
            f"POINTS 2\nDATA ascii\n0.1 0.2 0.3 {float(rgb_float)!r}\nnan nan nan 0\n")
    cloud = read_cloud(text.encode())
    assert len(cloud) == 1
    assert cloud.colors.tolist() == [[10, 20, 30]]


def test_ascii_pcd_with_packed_uint_rgb() -> None:
    text = ("FIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n"
            f"1 2 3 {(200 << 16) | (100 << 8) | 50}\n")
    assert read_cloud(text.encode()).colors.tolist() == [[200, 100, 50]]


def test_ascii_ply_with_float_colours_and_faces_after_vertices() -> None:
    text = ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
            "property float red\nproperty float green\nproperty float blue\nelement face 1\n"
            "property list uchar int vertex_indices\nend_header\n0 0 0 1 0 0\n1 1 1 0 1 0.5\n3 0 1 1\n")
    cloud = read_cloud(text.encode())
    assert cloud.points.tolist() == [[0, 0, 0], [1, 1, 1]]
    assert cloud.colors.tolist() == [[255, 0, 0], [0, 255, 128]]


def test_round_trips() -> None:
    rng = np.random.default_rng(1)
    cloud = Cloud(rng.normal(size=(500, 3)), rng.integers(0, 256, (500, 3), dtype=np.uint8))
    for writer in (write_pcd, write_ply):
        back = read_cloud(writer(cloud))
        np.testing.assert_allclose(back.points, cloud.points, atol=1e-6)
        np.testing.assert_array_equal(back.colors, cloud.colors)
    plain = Cloud(cloud.points, None)
    assert read_cloud(write_pcd(plain)).colors is None


@pytest.mark.parametrize("data, message", [
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nDATA ascii\n", "different lengths"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n", "truncated"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2\n", "values"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA lzma\n", "DATA mode"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 3 4 4\nTYPE F F F\nPOINTS 1\nDATA binary\n", "unsupported TYPE"),
    (b"VERSION 0.7\nFIELDS x y z\n", "no DATA line"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n", "no x y z"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n\x00\x00", "truncated"),
    (b"ply\nformat weird 1.0\nend_header\n", "not ascii or binary"),
    (b"solid cube\nfacet normal 0 0 1\n", "unknown cloud format"),
])
def test_malformed_files_name_the_problem(data: bytes, message: str) -> None:
    with pytest.raises(CloudFormatError, match=message):
        read_cloud(data)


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
