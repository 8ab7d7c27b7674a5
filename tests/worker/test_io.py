"""Cloud I/O: formats written by PCL and Open3D, round trips, and every bad input."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from worker.perception.cloud import Cloud, validate
from worker.perception.errors import CloudError
from worker.perception.io import lzf_compress_literal, lzf_decompress, pcd_bytes, ply_bytes, read_cloud


def _cloud(rng: np.random.Generator, n: int = 200) -> Cloud:
    return Cloud(rng.uniform(-0.1, 0.1, (n, 3)), rng.integers(0, 256, (n, 3)) / 255.0)


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(rng, mode):
    c = _cloud(rng)
    back = read_cloud(pcd_bytes(c, mode))
    np.testing.assert_allclose(back.points, c.points, atol=1e-6)
    np.testing.assert_allclose(back.colors, c.colors, atol=1e-9)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip(rng, binary):
    c = _cloud(rng)
    back = read_cloud(ply_bytes(c, binary))
    np.testing.assert_allclose(back.points, c.points, atol=1e-6)
    np.testing.assert_allclose(back.colors, c.colors, atol=1e-9)


def test_pcd_without_colour_round_trip(rng):
    c = Cloud(rng.normal(size=(50, 3)))
    back = read_cloud(pcd_bytes(c, "binary"))
    assert back.colors is None
    np.testing.assert_allclose(back.points, c.points, atol=1e-6)


def test_pcl_files(realdata):
    milk = read_cloud(realdata / "milk_color.pcd")  # binary_compressed, rgba as U
    assert len(milk) == 13704 and milk.has_colors
    scene = read_cloud(realdata / "milk_cartoon_all_small_clorox.pcd")  # organised 640x480
    assert len(scene) == 640 * 480 and scene.meta["height"] == 480
    bun = read_cloud(realdata / "bun4.pcd")  # PCD v.5 ascii, xyz only
    assert len(bun) == 361 and not bun.has_colors
    frag = read_cloud(realdata / "frag_115.ply")  # binary PLY with normals, colours and faces
    assert len(frag) == 64365 and frag.has_colors


def test_packed_rgb_float_and_uint_agree():
    head = ("VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F {t}\nCOUNT 1 1 1 1\n"
            "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n")
    packed = (10 << 16) | (20 << 8) | 30
    as_u = head.format(t="U").encode() + struct.pack("<fffI", 0, 0, 1, packed)
    as_f = head.format(t="F").encode() + struct.pack("<fff", 0, 0, 1) + struct.pack("<I", packed)
    for data in (as_u, as_f):
        np.testing.assert_allclose(read_cloud(data).colors[0] * 255, [10, 20, 30])


def test_ascii_packed_float_rgb():
    packed = np.array([(200 << 16) | (100 << 8) | 50], dtype=np.uint32).view(np.float32)[0]
    text = ("VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
            f"POINTS 2\nDATA ascii\n0 0 1 {packed!r}\n0.1 0 1 {packed!r}\n").replace("np.float32(", "").replace(")", "")
    np.testing.assert_allclose(read_cloud(text.encode()).colors[1] * 255, [200, 100, 50], atol=1e-6)


def test_lzf_back_references():
    # literal "abc", then a back-reference of length 9 at distance 3 (overlapping copy)
    stream = bytes([2]) + b"abc" + bytes([(7 << 5) | 0, 0, 2])
    assert lzf_decompress(stream, 3 + 9) == b"abc" + b"abc" * 3
    assert lzf_decompress(lzf_compress_literal(b"x" * 100), 100) == b"x" * 100


# ------------------------------------------------------------------------------ bad input

def _err(data, code):
    with pytest.raises(CloudError) as exc:
        read_cloud(data)
    assert exc.value.code == code, str(exc.value)
    return str(exc.value)


def test_empty_file():
    assert "empty" in _err(b"", "empty")


def test_unknown_format():
    assert "unknown" in _err(b"\x89PNG\r\n\x1a\n....", "unknown_format")
    assert "unknown" in _err(b"hello world\n1 2 3\n", "unknown_format")


def test_wrong_header():
    msg = _err(b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2\n", "bad_header")
    assert "'z'" in msg
    _err(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n", "bad_header")
    _err(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 5\nHEIGHT 1\nPOINTS 3\nDATA ascii\n", "bad_header")
    _err(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA lzma\n", "bad_header")
    _err(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n", "bad_header")  # no DATA line
    _err(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n", "bad_header")


def test_truncated_data(rng):
    c = _cloud(rng, 100)
    for mode in ("binary", "binary_compressed", "ascii"):
        data = pcd_bytes(c, mode)
        assert "truncated" in _err(data[: len(data) - 50], "truncated")
    ply = ply_bytes(c, True)
    _err(ply[:-7], "truncated")


def test_corrupt_compressed_data(rng):
    data = bytearray(pcd_bytes(_cloud(rng, 100), "binary_compressed"))
    header_end = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    data[header_end + 8] = 0xFF  # a back-reference before the start of the output
    with pytest.raises(CloudError):
        read_cloud(bytes(data))


def test_missing_file(tmp_path):
    with pytest.raises(CloudError) as exc:
        read_cloud(tmp_path / "nope.pcd")
    assert exc.value.code == "missing"


def test_validate_empty():
    with pytest.raises(CloudError, match="empty") as exc:
        validate(Cloud(np.zeros((0, 3)), np.zeros((0, 3))))
    assert exc.value.code == "empty"


def test_validate_nans(rng):
    c = _cloud(rng)
    pts = c.points.copy()
    pts[:20] = np.nan
    clean = validate(Cloud(pts, c.colors))
    assert len(clean) == 180 and np.isfinite(clean.points).all()
    with pytest.raises(CloudError, match="NaN") as exc:
        validate(Cloud(np.full((5, 3), np.nan), np.zeros((5, 3))))
    assert exc.value.code == "nan"


def test_validate_no_colour(rng):
    with pytest.raises(CloudError, match="no colour") as exc:
        validate(Cloud(rng.normal(0, 0.05, (50, 3))))
    assert exc.value.code == "no_color"
    assert len(validate(Cloud(rng.normal(0, 0.05, (50, 3))), require_color=False)) == 50


def test_validate_single_point():
    with pytest.raises(CloudError, match="single point") as exc:
        validate(Cloud(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]])))
    assert exc.value.code == "single_point"


def test_validate_duplicates(rng):
    with pytest.raises(CloudError, match="duplicate") as exc:
        validate(Cloud(np.tile([[0.1, 0.2, 0.3]], (100, 1)), np.full((100, 3), 0.5)))
    assert exc.value.code == "duplicates"
    c = _cloud(rng, 100)
    doubled = Cloud(np.vstack([c.points, c.points[:10]]), np.vstack([c.colors, c.colors[:10]]))
    assert len(validate(doubled)) == 100  # a few duplicates are dropped, not fatal


def test_validate_millimetres(rng):
    c = _cloud(rng)
    with pytest.raises(CloudError, match="millimetres") as exc:
        validate(Cloud(c.points * 1000, c.colors))
    assert exc.value.code == "scale"
    with pytest.raises(CloudError, match="scale"):
        validate(Cloud(c.points * 1e-3, c.colors))
