"""Hostile input costs nothing: the cloud readers under fuzzing, and the files of issue 19.

Every input, however mangled, either reads (and validates) to a cloud or raises CloudError, within a
time bound and a memory bound (tracemalloc's peak, which counts NumPy's buffers). The inputs are
seeded mutations of real PCL / Open3D files and of the library's own writers' output, drawn by
Hypothesis: numbers in the header replaced by hostile ones, bytes flipped, lines duplicated or
dropped, list properties inserted, bodies truncated.
"""

from __future__ import annotations

import re
import struct
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import REALDATA
from worker.perception.cloud import Cloud, validate
from worker.perception.errors import CloudError
from worker.perception.io import ReadLimits, pcd_bytes, ply_bytes, read_cloud

#: Generous per-input bounds: a refusal takes milliseconds, a real file tens of them.
# CPU seconds of the reading thread: a busy machine does not stretch them as it does wall-clock time
MAX_SECONDS_PER_INPUT = 1.0
#: Peak memory allowed beyond what the input itself could fairly need (float64 copies of its values).
MEMORY_SLACK_BYTES = 32 * 1024 * 1024
MEMORY_PER_INPUT_BYTE = 12
#: The API's own limits (backend/core/config.py defaults), as validate_cloud passes them.
API_LIMITS = ReadLimits(max_points=2_000_000, max_decoded_bytes=256 * 1024 * 1024)
HOSTILE_NUMBERS = ["-1", "0", "1", "3", "255", "65535", "2147483647", "4294967295", "2000000", "1000000000000",
                   "99999999999999999999", "1e9", "nan", "-2147483648"]
REAL_FILES = ["bun4.pcd", "milk_color.pcd", "cloud_bin_0.pcd"]


def _generated_seeds() -> list[bytes]:
    rng = np.random.default_rng(7)
    cloud = Cloud(rng.uniform(-0.1, 0.1, (300, 3)), rng.integers(0, 256, (300, 3)) / 255.0)
    seeds = [pcd_bytes(cloud, mode) for mode in ("ascii", "binary", "binary_compressed")]
    seeds += [ply_bytes(cloud, True), ply_bytes(cloud, False)]
    # a mesh: faces (lists) before and after the vertices, in binary and ascii
    faces = np.zeros(50, dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"], faces["v"] = 3, rng.integers(0, 300, (50, 3))
    vertex = ("element vertex 300\nproperty float x\nproperty float y\nproperty float z\n")
    face = "element face 50\nproperty list uchar int vertex_indices\n"
    points = cloud.points.astype("<f4").tobytes()
    seeds.append(f"ply\nformat binary_little_endian 1.0\n{face}{vertex}end_header\n".encode() + faces.tobytes() + points)
    seeds.append(f"ply\nformat binary_little_endian 1.0\n{vertex}{face}end_header\n".encode() + points + faces.tobytes())
    ascii_faces = "".join(f"3 {a} {b} {c}\n" for a, b, c in faces["v"])
    ascii_points = "".join(f"{x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in cloud.points)
    seeds.append(f"ply\nformat ascii 1.0\n{face}{vertex}end_header\n{ascii_faces}{ascii_points}".encode())
    return seeds


def _seeds() -> list[bytes]:
    real = [(REALDATA / name).read_bytes() for name in REAL_FILES if (REALDATA / name).exists()]
    return real + _generated_seeds()


SEEDS = _seeds()
_NUMBER = re.compile(rb"-?\d+")


def _header_end(data: bytes) -> int:
    for marker in (b"end_header\n", b"\nDATA "):
        at = data.find(marker)
        if at >= 0:
            return data.find(b"\n", at + 1) + 1 if marker.startswith(b"\n") else at + len(marker)
    return min(len(data), 512)


def _mutate(data: bytes, ops: list[tuple[str, int, int]]) -> bytes:
    """Apply (kind, where, what) mutations; ``where`` and ``what`` are taken modulo what fits."""
    out = bytearray(data)
    for kind, where, what in ops:
        head = _header_end(bytes(out)) or 1
        if kind == "number":  # a header number becomes a hostile one
            numbers = list(_NUMBER.finditer(bytes(out[:head])))
            if numbers:
                m = numbers[where % len(numbers)]
                out[m.start():m.end()] = HOSTILE_NUMBERS[what % len(HOSTILE_NUMBERS)].encode()
        elif kind == "flip":  # a byte anywhere, mostly in the header and just after it
            span = min(len(out), head + 64) if what % 4 else len(out)
            if span:
                out[where % span] = what & 0xFF
        elif kind == "truncate":
            out = out[: where % (len(out) + 1)]
        elif kind == "line":  # a header line duplicated, dropped or turned into a list property
            lines = bytes(out[:head]).split(b"\n")
            i = where % len(lines)
            if what % 3 == 0:
                lines.insert(i, lines[i])
            elif what % 3 == 1 and len(lines) > 1:
                del lines[i]
            else:
                lines.insert(i, b"property list char char vertex_indices")
            out = bytearray(b"\n".join(lines)) + out[head:]
        elif kind == "lzf":  # the compressed block's sizes
            at = bytes(out).find(b"binary_compressed\n")
            if at >= 0 and len(out) >= at + 26:
                pos = at + 18 + 4 * (where % 2)
                out[pos:pos + 4] = struct.pack("<I", (what * 2654435761) & 0xFFFFFFFF)
    return bytes(out)


def _read_bounded(data: bytes) -> Cloud | CloudError:
    """Read and validate as the API does, asserting the time and memory bounds."""
    tracemalloc.start()
    t0 = time.thread_time()
    try:
        cloud = validate(read_cloud(data, name="fuzz", limits=API_LIMITS), require_color=False, max_extent_m=1e9,
                         min_points=1, name="fuzz")
        result: Cloud | CloudError = cloud
    except CloudError as exc:  # anything else propagates and fails the test
        result = exc
    finally:
        elapsed = time.thread_time() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert elapsed < MAX_SECONDS_PER_INPUT, f"{elapsed:.2f} s for an input of {len(data)} bytes: {data[:300]!r}"
    assert peak < MEMORY_SLACK_BYTES + MEMORY_PER_INPUT_BYTE * len(data), f"peak {peak} bytes: {data[:300]!r}"
    if isinstance(result, Cloud):
        assert result.points.ndim == 2 and result.points.shape[1] == 3 and np.isfinite(result.points).all()
        assert result.colors is None or result.colors.shape == result.points.shape
    return result


MUTATION = st.tuples(st.sampled_from(["number", "flip", "truncate", "line", "lzf"]),
                     st.integers(0, 2**20), st.integers(0, 2**20))


@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, len(SEEDS) - 1), ops=st.lists(MUTATION, min_size=1, max_size=4))
def test_mutated_clouds_read_or_raise_cloud_error_quickly(seed: int, ops: list[tuple[str, int, int]]) -> None:
    _read_bounded(_mutate(SEEDS[seed], ops))


@pytest.mark.parametrize("index", range(len(SEEDS)))
def test_the_seeds_themselves_read(index: int) -> None:
    assert isinstance(_read_bounded(SEEDS[index]), Cloud)


# --------------------------------------------------------------------------------- issue 19's files

def hostile_ply_faces(declared: int = 2_000_000, size: int = 377) -> bytes:
    """A binary PLY declaring ``declared`` faces of char lists before its vertices, the first of length -1."""
    header = (f"ply\nformat binary_little_endian 1.0\nelement face {declared}\n"
              "property list char char vertex_indices\nelement vertex 10\nproperty float x\nproperty float y\n"
              "property float z\nend_header\n").encode()
    return header + b"\xff" + bytes(max(0, size - len(header) - 1))


def hostile_pcd_bomb(points: int = 6_250_000) -> bytes:
    """A binary_compressed PCD whose 1.1 MB of LZF back-references claim ``points`` × 16 bytes (100 MB)."""
    header = (f"VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH {points}\nHEIGHT 1\n"
              f"POINTS {points}\nDATA binary_compressed\n").encode()
    usize = points * 16
    stream = b"\x00\x00" + bytes([7 << 5, 255, 0]) * ((usize - 1) // 264)
    return header + struct.pack("<II", len(stream), usize) + stream


@pytest.mark.parametrize("data, words", [
    (hostile_ply_faces(), ["2000000 items of 'face'", "only"]),
    (hostile_ply_faces(10**12), ["1000000000000 items of 'face'"]),
    (hostile_pcd_bomb(), ["6250000 points", "at most 2000000"]),
], ids=["ply-faces-first", "ply-10^12-faces", "pcd-bomb"])
def test_issue_19_files_are_refused_in_milliseconds(data: bytes, words: list[str]) -> None:
    t0 = time.thread_time()
    result = _read_bounded(data)
    assert time.thread_time() - t0 < 0.1
    assert isinstance(result, CloudError)
    for word in words:
        assert word in str(result), str(result)


def test_a_bomb_within_the_point_limit_is_bounded_by_the_decoded_bytes() -> None:
    # 200,000 points of 4096 bytes (padding fields) would decompress to 800 MB: the header alone is refused
    header = (b"VERSION 0.7\nFIELDS x y z pad\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1021\nWIDTH 200000\nHEIGHT 1\n"
              b"POINTS 200000\nDATA binary_compressed\n")
    data = header + struct.pack("<II", 1 << 20, 200_000 * 4096) + bytes(1 << 20)
    result = _read_bounded(data)
    assert isinstance(result, CloudError) and result.code == "too_large" and "at most 268435456" in str(result)


def test_lists_before_the_vertices_are_skipped_by_arithmetic(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    points = rng.uniform(-0.1, 0.1, (1000, 3)).astype("<f4")
    faces = np.zeros(1_000_000, dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    header = (b"ply\nformat binary_little_endian 1.0\nelement face 1000000\nproperty list uchar int vertex_indices\n"
              b"element vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    t0 = time.thread_time()
    cloud = read_cloud(header + faces.tobytes() + points.tobytes())
    assert time.thread_time() - t0 < 0.2  # a million faces, no Python loop over them
    np.testing.assert_allclose(cloud.points, points, atol=1e-7)
    faces["n"][10] = 4  # varying lengths before the vertices: refused beyond the walked bound, in words
    with pytest.raises(CloudError, match="list lengths vary"):
        read_cloud(header + faces.tobytes() + points.tobytes())


def test_a_header_line_of_megabytes_is_refused_before_it_is_split() -> None:
    # split into words, 32 MiB of "a " would be 16 million strings (about 1 GB)
    data = b"VERSION 0.7\nFIELDS x y z" + b" a" * (16 * 1024 * 1024) + b"\nDATA ascii\n"
    tracemalloc.start()
    with pytest.raises(CloudError, match="header line 2 is longer than 65536 bytes"):
        read_cloud(data)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 1024 * 1024


@given(text=st.text(alphabet=" \n\t1a.", max_size=60), chunk=st.integers(1, 9), count=st.integers(0, 30))
@settings(max_examples=300, deadline=None, derandomize=True)
def test_chunked_scans_count_tokens_and_lines_like_split(text: str, chunk: int, count: int) -> None:
    from worker.perception import io as cloud_io

    data = text.encode()
    old, cloud_io.SCAN_CHUNK_BYTES = cloud_io.SCAN_CHUNK_BYTES, chunk
    try:
        tokens = [m.end() for m in re.finditer(rb"\S+", data)]
        assert cloud_io._token_count(data) == len(tokens)
        expected = (tokens[count - 1], count) if 0 < count <= len(tokens) else (-1, len(tokens))
        if count > 0:
            assert cloud_io._after_tokens(data, count) == expected
        lines = data.splitlines(keepends=True) if b"\r" not in data else None
        if lines is not None and count > 0:
            ends = list(np.cumsum([len(line) for line in lines]))
            want = (int(ends[count - 1]), count) if count <= len(lines) else (-1, len(lines))
            assert cloud_io._after_lines(data, count) == want
    finally:
        cloud_io.SCAN_CHUNK_BYTES = old


def test_ascii_scans_hold_no_entry_per_line_or_value() -> None:
    # 16 million empty lines declared as faces before the vertices: counted piece by piece
    header = (b"ply\nformat ascii 1.0\nelement face 16000000\nproperty list uchar int vertex_indices\n"
              b"element vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    data = header + b"\n" * 16_000_000 + b"0 0 0\n1 0 0\n0 1 0\n"
    tracemalloc.start()
    cloud = read_cloud(data)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(cloud) == 3 and peak < 24 * 1024 * 1024, peak
