"""Reading and writing point clouds: PCD (ascii, binary, binary_compressed) and PLY.

PCD files as PCL writes them: fields ``x y z`` plus ``rgb`` or ``rgba`` packed into one 4-byte
field (type ``F`` — the uint32 bit pattern stored in a float — or ``U``), extra fields (normals,
curvature, descriptors) skipped. PLY: ``vertex`` elements with ``x y z`` and optional
``red green blue`` (uchar or float), ascii or binary of either endianness; other elements skipped.

Every malformed input raises :class:`~worker.perception.errors.CloudError` naming the problem.
Reading does not validate geometry; call :func:`worker.perception.cloud.validate` for that.

Uploads are hostile until read (the web process parses them), so every count or size a header
declares is checked against the bytes actually present and against :class:`ReadLimits` before
anything loops over it or allocates for it: a refusal costs milliseconds whatever the header claims.
"""

from __future__ import annotations

import io as _io
import logging
import struct
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from .cloud import Cloud
from .errors import CloudError

log = logging.getLogger(__name__)

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
              ("U", 8): "u8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}

#: The library's own ceilings; the API passes tighter ones from its settings (backend/core/config.py).
MAX_POINTS = 50_000_000
MAX_DECODED_BYTES = 1 << 30
#: Fields of one PCD point, or properties of one PLY element (PCL's largest descriptors have a few dozen).
MAX_FIELDS = 256
#: Elements of one PLY file (vertex, face, edge, material, ...).
MAX_PLY_ELEMENTS = 64
#: Bytes of one PCD point or one fixed-size PLY row (a SHOT descriptor point is about 1.4 KiB).
MAX_POINT_BYTES = 8192
#: Header lines read before giving up on finding its end, and the longest one (a FIELDS line of
#: MAX_FIELDS names is a few KiB): a line is split into words, so its length bounds that list.
MAX_HEADER_LINES = 200
MAX_HEADER_LINE_BYTES = 64 * 1024
#: An LZF back-reference of 3 bytes yields at most 264 bytes, so no stream expands more than this.
LZF_MAX_EXPANSION = 88
#: Rows of a binary PLY element whose list lengths vary that are walked one by one before the
#: vertices (uniform lists, such as triangles, are skipped by arithmetic whatever their number).
MAX_VARYING_LIST_ROWS = 100_000
#: Bytes of ascii text scanned at a time when counting its values or lines.
SCAN_CHUNK_BYTES = 1 << 20

_WHITESPACE = np.zeros(256, dtype=bool)
_WHITESPACE[[9, 10, 11, 12, 13, 32]] = True


@dataclass(frozen=True)
class ReadLimits:
    """What one file may declare: points (PCD points, PLY vertices) and bytes once decompressed."""

    max_points: int = MAX_POINTS
    max_decoded_bytes: int = MAX_DECODED_BYTES


DEFAULT_LIMITS = ReadLimits()


def detect_format(data: bytes, name: str = "") -> str:
    """``"pcd"`` or ``"ply"`` from the file's first bytes (falling back to the name's suffix)."""
    head = data[:512].lstrip()
    if head.startswith(b"ply"):
        return "ply"
    text = head.decode("latin-1")
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.split()[0].upper() in {"VERSION", "FIELDS"}:
            return "pcd"
        break
    suffix = Path(name).suffix.lower()
    if suffix in {".pcd", ".ply"} and not data:
        raise CloudError(f"{name or 'input'}: empty file", "empty")
    raise CloudError(
        f"{name or 'input'}: unknown point-cloud format (expected a PCD or PLY file)", "unknown_format"
    )


def read_cloud(source: str | Path | bytes | BinaryIO, fmt: str | None = None, name: str | None = None,
               limits: ReadLimits = DEFAULT_LIMITS) -> Cloud:
    """Read a PCD or PLY cloud from a path, bytes or a binary file object.

    ``fmt`` (``"pcd"`` / ``"ply"``) overrides detection from the content; ``limits`` bounds what the
    file may declare (a header beyond them is refused before its data is read).
    """
    if isinstance(source, (str, Path)):
        name = name or str(source)
        try:
            data = Path(source).read_bytes()
        except FileNotFoundError as exc:
            raise CloudError(f"{source}: no such file", "missing") from exc
    elif isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
    else:
        data = source.read()
    name = name or "input"
    if not data:
        raise CloudError(f"{name}: empty file", "empty")
    fmt = fmt or detect_format(data, name)
    if fmt == "pcd":
        return parse_pcd(data, name, limits)
    if fmt == "ply":
        return parse_ply(data, name, limits)
    raise CloudError(f"{name}: unknown point-cloud format {fmt!r}", "unknown_format")


# ------------------------------------------------------------------------------------ shared checks

def _split_header(data: bytes, name: str, terminator: str) -> tuple[list[str], int]:
    """Header lines up to and including the ``terminator`` keyword, and the body offset."""
    pos = 0
    lines: list[str] = []
    while True:
        end = data.find(b"\n", pos, pos + MAX_HEADER_LINE_BYTES + 1)
        if end < 0:
            if len(data) - pos > MAX_HEADER_LINE_BYTES:
                raise CloudError(f"{name}: header line {len(lines) + 1} is longer than {MAX_HEADER_LINE_BYTES} bytes "
                                 f"(no {terminator} line before it)", "bad_header")
            raise CloudError(f"{name}: header has no {terminator} line", "bad_header")
        line = data[pos:end].decode("latin-1").strip()
        pos = end + 1
        lines.append(line)
        if line.split(maxsplit=1)[:1] and line.split()[0].upper() == terminator.upper():
            return lines, pos
        if len(lines) > MAX_HEADER_LINES:
            raise CloudError(f"{name}: header has no {terminator} line in its first {MAX_HEADER_LINES} lines", "bad_header")


def _check_points(name: str, what: str, declared: int, limits: ReadLimits) -> None:
    """A declared point count is a count, and within the limit."""
    if declared < 0:
        raise CloudError(f"{name}: the header declares {declared} {what}, a negative count", "bad_header")
    if declared > limits.max_points:
        raise CloudError(f"{name}: the header declares {declared} {what}; at most {limits.max_points} are accepted",
                         "too_many")


def _check_present(name: str, what: str, need: int, have: int) -> None:
    """The bytes a header declares are in the file."""
    if need > have:
        raise CloudError(f"{name}: truncated data: the header declares {what}, {need} bytes, "
                         f"but only {have} bytes follow", "truncated")


def _scan_chunks(text: memoryview | bytes) -> Iterator[tuple[int, np.ndarray, bool]]:
    """``(offset, bytes, last)`` of the text in SCAN_CHUNK_BYTES pieces, each with one byte of the next
    (so a token's end at a piece's edge is seen): scans hold a piece's worth of temporaries, never one
    entry per token or line of the whole text."""
    raw = np.frombuffer(text, dtype=np.uint8)
    for a in range(0, max(len(raw), 1), SCAN_CHUNK_BYTES):
        yield a, raw[a:a + SCAN_CHUNK_BYTES + 1], a + SCAN_CHUNK_BYTES >= len(raw)


def _token_ends_in(piece: np.ndarray, last: bool) -> np.ndarray:
    """Offsets (in the piece) just past each token ending in it; its extra byte belongs to the next piece."""
    ws = _WHITESPACE[piece]
    ends = np.flatnonzero(~ws[:-1] & ws[1:]) + 1
    if last and ws.size and not ws[-1]:
        ends = np.append(ends, ws.size)
    return ends


def _after_tokens(text: memoryview | bytes, count: int) -> tuple[int, int]:
    """(offset just past the ``count``-th whitespace-separated token, or -1 when there are fewer; the
    tokens counted, all of them when there are fewer)."""
    seen = 0
    for a, piece, last in _scan_chunks(text):
        ends = _token_ends_in(piece, last)
        if seen + len(ends) >= count:
            return a + int(ends[count - seen - 1]), count
        seen += len(ends)
    return -1, seen


def _token_count(text: memoryview | bytes) -> int:
    return sum(len(_token_ends_in(piece, last)) for _, piece, last in _scan_chunks(text))


def _after_lines(text: memoryview | bytes, count: int) -> tuple[int, int]:
    """(offset just past the ``count``-th line, or -1 when there are fewer; the lines counted). A last
    line without its newline counts."""
    if count == 0:
        return 0, 0
    seen = 0
    for a, piece, _ in _scan_chunks(text):
        newlines = piece[:SCAN_CHUNK_BYTES] == 10
        n = int(np.count_nonzero(newlines))
        if seen + n >= count:
            return a + int(np.flatnonzero(newlines)[count - seen - 1]) + 1, count
        seen += n
    if len(text) and text[-1] != 10:  # an unterminated last line
        seen += 1
        if seen == count:
            return len(text), count
    return -1, seen


def _ascii_values(text: memoryview | bytes, count: int, name: str, what: str, exact: bool = False) -> np.ndarray:
    """The first ``count`` numbers of an ascii body as float64, or CloudError (too few, not numbers, or
    with ``exact`` more than ``count``).

    Bounded by the text actually present: tokens are counted before any is converted."""
    if count == 0:
        if exact and _token_count(text):
            raise CloudError(f"{name}: malformed rows: they hold values, but the header declares {what}", "truncated")
        return np.zeros(0)
    # every value takes at least one character and one separator: refuse a count the text cannot hold
    if count > (len(text) + 1) // 2:
        raise CloudError(f"{name}: truncated data: the header declares {what}, {count} values, but the "
                         f"{len(text)} bytes of text hold at most {(len(text) + 1) // 2}", "truncated")
    end, seen = _after_tokens(text, count)
    if end < 0:
        raise CloudError(f"{name}: truncated data: the header declares {what}, {count} values, "
                         f"but the file holds {seen}", "truncated")
    if exact and _token_count(text[end:]):
        raise CloudError(f"{name}: malformed rows: they hold more values than the header declares ({what}, "
                         f"{count} values)", "truncated")
    chunk = bytes(text[:end]).decode("latin-1")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # NumPy warns (or raises) on text that is not a number
        try:
            values = np.fromstring(chunk, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning) as exc:
            raise CloudError(f"{name}: a value of {what} is not a number", "truncated") from exc
    if len(values) != count:
        raise CloudError(f"{name}: a value of {what} is not a number", "truncated")
    return values


# --------------------------------------------------------------------------------------------- PCD

def lzf_decompress(data: bytes | memoryview, expected: int) -> bytes:
    """Decompress an LZF stream (the codec of PCD ``binary_compressed``) that must yield ``expected`` bytes.

    Stops at the first byte beyond ``expected``: a stream never decodes to more than its header said.
    Overlapping back-references (runs) are copied by repetition, not byte by byte."""
    out = bytearray()
    i, n = 0, len(data)
    try:
        while i < n:
            ctrl = data[i]
            i += 1
            if ctrl < 32:
                length = ctrl + 1
                if i + length > n:
                    raise CloudError("truncated compressed data", "truncated")
                if len(out) + length > expected:
                    raise CloudError(f"compressed data decodes to more than the {expected} bytes the header says", "truncated")
                out += data[i:i + length]
                i += length
                continue
            length = ctrl >> 5
            if length == 7:
                length += data[i]
                i += 1
            distance = ((ctrl & 0x1F) << 8) + data[i] + 1
            i += 1
            length += 2
            ref = len(out) - distance
            if ref < 0:
                raise CloudError("corrupt compressed data (back-reference before start)", "truncated")
            if len(out) + length > expected:
                raise CloudError(f"compressed data decodes to more than the {expected} bytes the header says", "truncated")
            if distance >= length:
                out += out[ref:ref + length]
            else:  # the copy overlaps what it writes: a period of `distance` bytes, repeated
                period = bytes(out[ref:])
                out += (period * (length // distance + 1))[:length]
    except IndexError as exc:
        raise CloudError("truncated compressed data", "truncated") from exc
    if len(out) != expected:
        raise CloudError(f"compressed data decodes to {len(out)} bytes, header says {expected}", "truncated")
    return bytes(out)


def lzf_compress_literal(data: bytes) -> bytes:
    """A valid LZF stream holding ``data`` as literal runs (no back-references).

    Any LZF decoder (PCL's included) reads it; it is 1/32 larger than the input, a fair price for
    a writer that needs no compression library.
    """
    out = bytearray()
    for start in range(0, len(data), 32):
        chunk = data[start:start + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def _unpack_rgb(raw: np.ndarray) -> np.ndarray:
    """Packed 0x00RRGGBB (uint32 bit pattern) to (N, 3) floats in [0, 1]."""
    u = raw.view(np.uint32) if raw.dtype.itemsize == 4 else raw.astype(np.uint32)
    rgb = np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=1)
    return rgb.astype(np.float64) / 255.0


def _pack_rgb(colors: np.ndarray) -> np.ndarray:
    c = np.clip(np.round(np.asarray(colors) * 255.0), 0, 255).astype(np.uint32)
    return (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]


@dataclass(frozen=True)
class _PcdHeader:
    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    width: int
    height: int
    n_points: int
    mode: str


def _pcd_header(lines: list[str], name: str, limits: ReadLimits) -> _PcdHeader:
    """The header's fields and counts, each checked against the limits before any data is read."""
    header: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    try:
        fields = header["FIELDS"]
        n_fields = len(fields)
        if n_fields > MAX_FIELDS:
            raise CloudError(f"{name}: wrong PCD header: {n_fields} fields; at most {MAX_FIELDS} are read", "bad_header")
        sizes = [int(s) for s in header.get("SIZE", ["4"] * n_fields)]
        types = [t.upper() for t in header.get("TYPE", ["F"] * n_fields)]
        counts = [int(c) for c in header.get("COUNT", ["1"] * n_fields)]
        width = int(header.get("WIDTH", header.get("POINTS", ["0"]))[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n_points = int(header.get("POINTS", [str(width * height)])[0])
        mode = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as exc:
        if isinstance(exc, CloudError):
            raise
        raise CloudError(f"{name}: wrong PCD header ({exc.__class__.__name__}: {exc})", "bad_header") from exc
    if not (len(sizes) == len(types) == len(counts) == n_fields):
        raise CloudError(
            f"{name}: wrong PCD header: FIELDS/SIZE/TYPE/COUNT have {n_fields}/{len(sizes)}/{len(types)}/{len(counts)} entries",
            "bad_header",
        )
    _check_points(name, "points", n_points, limits)
    if width < 0 or height < 0 or n_points != width * height:
        raise CloudError(f"{name}: wrong PCD header: POINTS {n_points} vs WIDTH×HEIGHT {width}×{height}", "bad_header")
    for axis in ("x", "y", "z"):
        if axis not in fields:
            raise CloudError(f"{name}: wrong PCD header: no '{axis}' field", "bad_header")
    for field_name, count in zip(fields, counts):
        if not 1 <= count <= MAX_POINT_BYTES:
            raise CloudError(f"{name}: wrong PCD header: field '{field_name}' has COUNT {count}", "bad_header")
    for t, s in zip(types, sizes):
        if (t, s) not in _PCD_TYPES:
            raise CloudError(f"{name}: wrong PCD header: unsupported TYPE/SIZE {(t, s)}", "bad_header")
    point_bytes = sum(s * c for s, c in zip(sizes, counts))
    if point_bytes > MAX_POINT_BYTES:
        raise CloudError(f"{name}: wrong PCD header: a point of {point_bytes} bytes; at most {MAX_POINT_BYTES} are read",
                         "bad_header")
    return _PcdHeader(fields, sizes, types, counts, width, height, n_points, mode)


def _pcd_ascii_columns(h: _PcdHeader, body: memoryview, name: str) -> dict[str, np.ndarray]:
    cols = sum(h.counts)
    values = _ascii_values(body, cols * h.n_points, name, f"{h.n_points} points × {cols} columns")
    table = values.reshape(h.n_points, cols)
    offsets = np.cumsum([0] + h.counts)
    columns = {}
    for f, t, off in zip(h.fields, h.types, offsets[:-1]):
        col = table[:, off]
        if f in ("rgb", "rgba"):
            # ascii PCL writes packed rgb as the float of the bit pattern, or as an integer
            col = col.astype(np.float32).view(np.uint32) if t == "F" else _to_uint32(col)
        columns[f] = col
    return columns


def _to_uint32(values: np.ndarray) -> np.ndarray:
    """Numbers as uint32 without overflow warnings (a hostile file may hold NaN or 1e300 as rgb)."""
    return np.nan_to_num(np.asarray(values, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0).clip(0, 2**32 - 1).astype(np.uint32)


def _pcd_binary_columns(h: _PcdHeader, payload: memoryview, name: str, limits: ReadLimits) -> dict[str, np.ndarray]:
    dtypes = [_PCD_TYPES[(t, s)] for t, s in zip(h.types, h.sizes)]
    row = np.dtype([(f"{f}__{i}", dt, (c,)) if c > 1 else (f"{f}__{i}", dt)
                    for i, (f, dt, c) in enumerate(zip(h.fields, dtypes, h.counts))])
    need = row.itemsize * h.n_points
    what = f"{h.n_points} points × {row.itemsize} bytes"
    if h.mode == "binary":
        _check_present(name, what, need, len(payload))
        arr = np.frombuffer(payload, dtype=row, count=h.n_points)
        return {f: arr[f"{f}__{i}"] for i, f in enumerate(h.fields)}
    if len(payload) < 8:
        raise CloudError(f"{name}: truncated data: no compressed-size header", "truncated")
    csize, usize = struct.unpack("<II", payload[:8])
    if usize != need:
        raise CloudError(f"{name}: wrong PCD header: the compressed block says it holds {usize} bytes, but {what} "
                         f"are {need}", "bad_header")
    if need > limits.max_decoded_bytes:
        raise CloudError(f"{name}: {what} decompress to {need} bytes; at most {limits.max_decoded_bytes} are accepted",
                         "too_large")
    if len(payload) - 8 < csize:
        raise CloudError(f"{name}: truncated data: {len(payload) - 8} of {csize} compressed bytes", "truncated")
    if usize > csize * LZF_MAX_EXPANSION:
        raise CloudError(f"{name}: corrupt compressed data: {csize} compressed bytes cannot hold the {usize} bytes "
                         f"the header says (LZF expands at most {LZF_MAX_EXPANSION}×)", "truncated")
    try:
        raw = lzf_decompress(payload[8:8 + csize], usize)
    except CloudError as exc:
        raise CloudError(f"{name}: {exc}", exc.code) from exc
    # binary_compressed is column-major: all of field 0, then all of field 1, ...
    columns, pos = {}, 0
    for f, dt, c in zip(h.fields, dtypes, h.counts):
        nbytes = np.dtype(dt).itemsize * c * h.n_points
        col = np.frombuffer(raw, dtype=dt, count=c * h.n_points, offset=pos)
        columns[f] = col.reshape(h.n_points, c) if c > 1 else col
        pos += nbytes
    return columns


def _first(col: np.ndarray) -> np.ndarray:
    """A field's first value per point (a field with COUNT > 1 is (N, COUNT))."""
    return col[:, 0] if col.ndim == 2 else col


def parse_pcd(data: bytes, name: str = "input", limits: ReadLimits = DEFAULT_LIMITS) -> Cloud:
    """Parse PCD bytes (v0.5–0.7; ascii, binary or binary_compressed)."""
    lines, body = _split_header(data, name, "DATA")
    h = _pcd_header(lines, name, limits)
    payload = memoryview(data)[body:]
    if h.mode == "ascii":
        columns = _pcd_ascii_columns(h, payload, name)
    elif h.mode in ("binary", "binary_compressed"):
        columns = _pcd_binary_columns(h, payload, name, limits)
    else:
        raise CloudError(f"{name}: wrong PCD header: unknown DATA mode {h.mode!r}", "bad_header")

    with np.errstate(invalid="ignore", over="ignore"):  # a signalling NaN in the file is just a NaN point
        pts = np.stack([np.asarray(_first(columns[a]), dtype=np.float64) for a in ("x", "y", "z")], axis=1)
        colors = _pcd_colors(columns)
    return Cloud(pts, colors, {"source": name, "width": h.width, "height": h.height})


def _pcd_colors(columns: dict[str, np.ndarray]) -> np.ndarray | None:
    colors = None
    for key in ("rgb", "rgba"):
        if key in columns:
            raw_col = np.ascontiguousarray(_first(columns[key]))
            if raw_col.dtype.kind == "f" and raw_col.dtype.itemsize == 4:
                raw_col = raw_col.view(np.uint32)
            colors = _unpack_rgb(raw_col if raw_col.dtype == np.uint32 else _to_uint32(raw_col))
            break
    if colors is None and all(k in columns for k in ("r", "g", "b")):
        scale = 255.0 if np.asarray(columns["r"]).dtype.kind in "ui" else 1.0
        colors = np.stack([np.asarray(_first(columns[k]), dtype=np.float64) / scale for k in "rgb"], axis=1)
    return colors


def write_pcd(path_or_file: str | Path | BinaryIO, cloud: Cloud, mode: str = "binary") -> None:
    """Write a PCD v0.7 file: ``x y z`` (float) plus packed float ``rgb`` when colours exist.

    ``mode`` is ``"ascii"``, ``"binary"`` or ``"binary_compressed"``.
    """
    data = pcd_bytes(cloud, mode)
    if isinstance(path_or_file, (str, Path)):
        Path(path_or_file).write_bytes(data)
    else:
        path_or_file.write(data)


def pcd_bytes(cloud: Cloud, mode: str = "binary") -> bytes:
    """The bytes of :func:`write_pcd`."""
    if mode not in ("ascii", "binary", "binary_compressed"):
        raise ValueError(f"unknown PCD mode {mode!r}")
    n = len(cloud)
    has_rgb = cloud.colors is not None
    fields = "x y z rgb" if has_rgb else "x y z"
    k = 4 if has_rgb else 3
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {fields}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
        f"COUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\nDATA {mode}\n"
    ).encode()
    xyz = cloud.points.astype(np.float32)
    rgb = _pack_rgb(cloud.colors).astype(np.uint32) if cloud.colors is not None else None
    if mode == "ascii":
        buf = _io.StringIO()
        for i in range(n):
            x, y, z = xyz[i]
            if rgb is not None:
                buf.write(f"{x!r} {y!r} {z!r} {rgb[i].view(np.float32)!r}\n".replace("np.float32(", "").replace(")", ""))
            else:
                buf.write(f"{float(x)!r} {float(y)!r} {float(z)!r}\n")
        return header + buf.getvalue().encode()
    if mode == "binary":
        row = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("rgb", "<u4")] if has_rgb else []))
        row["x"], row["y"], row["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if rgb is not None:
            row["rgb"] = rgb
        return header + row.tobytes()
    cols = [xyz[:, 0].astype("<f4").tobytes(), xyz[:, 1].astype("<f4").tobytes(), xyz[:, 2].astype("<f4").tobytes()]
    if rgb is not None:
        cols.append(rgb.astype("<u4").tobytes())
    raw = b"".join(cols)
    comp = lzf_compress_literal(raw)
    return header + struct.pack("<II", len(comp), len(raw)) + comp


# --------------------------------------------------------------------------------------------- PLY

@dataclass(frozen=True)
class _PlyProperty:
    name: str
    dtype: str  # the value's (a list's items') NumPy type code, without byte order
    count_dtype: str | None = None  # a list's length type; None for a scalar property


@dataclass(frozen=True)
class _PlyElement:
    name: str
    count: int
    props: tuple[_PlyProperty, ...]

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype is not None for p in self.props)


def _ply_header(lines: list[str], name: str, limits: ReadLimits) -> tuple[str, list[_PlyElement]]:
    """The format and the elements, every count and property checked before any data is read."""
    if not lines or lines[0] != "ply":
        raise CloudError(f"{name}: wrong PLY header: first line is not 'ply'", "bad_header")
    fmt = None
    raw: list[tuple[str, int, list[_PlyProperty]]] = []
    line = ""
    try:
        for line in lines[1:]:
            parts = line.split()
            if not parts or parts[0] in ("comment", "obj_info", "end_header"):
                continue
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                if len(raw) >= MAX_PLY_ELEMENTS:
                    raise CloudError(f"{name}: wrong PLY header: more than {MAX_PLY_ELEMENTS} elements", "bad_header")
                count = int(parts[2])
                if count < 0:
                    raise CloudError(f"{name}: wrong PLY header: element '{parts[1]}' declares {count} items, "
                                     "a negative count", "bad_header")
                raw.append((parts[1], count, []))
            elif parts[0] == "property":
                props = raw[-1][2]
                if len(props) >= MAX_FIELDS:
                    raise CloudError(f"{name}: wrong PLY header: element '{raw[-1][0]}' has more than {MAX_FIELDS} "
                                     "properties", "bad_header")
                if parts[1] == "list":
                    count_type = _PLY_TYPES[parts[2]]
                    if count_type[0] == "f":
                        raise CloudError(f"{name}: wrong PLY header: list '{parts[4]}' of element '{raw[-1][0]}' has a "
                                         f"{parts[2]} length; a length is an integer", "bad_header")
                    prop = _PlyProperty(parts[4], _PLY_TYPES[parts[3]], count_type)
                else:
                    prop = _PlyProperty(parts[2], _PLY_TYPES[parts[1]])
                if any(p.name == prop.name for p in props):
                    raise CloudError(f"{name}: wrong PLY header: element '{raw[-1][0]}' has two properties "
                                     f"'{prop.name}'", "bad_header")
                props.append(prop)
    except (IndexError, KeyError, ValueError) as exc:
        if isinstance(exc, CloudError):
            raise
        raise CloudError(f"{name}: wrong PLY header near {line!r}", "bad_header") from exc
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CloudError(f"{name}: wrong PLY header: format {fmt!r}", "bad_header")
    elements = [_PlyElement(e, count, tuple(props)) for e, count, props in raw]
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise CloudError(f"{name}: wrong PLY header: no vertex element", "bad_header")
    names = [p.name for p in vertex.props]
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise CloudError(f"{name}: wrong PLY header: vertex has no '{axis}' property", "bad_header")
    if vertex.has_lists:
        raise CloudError(f"{name}: list properties on vertices are not supported", "bad_header")
    _check_points(name, "vertices", vertex.count, limits)
    return fmt, elements


def _ply_ascii_columns(data: bytes, body: int, elements: list[_PlyElement], name: str) -> dict[str, tuple[np.ndarray, str]]:
    """Vertex columns of an ascii PLY: one line per item, so the elements before the vertices are skipped
    by counting lines (vectorised), and every element's declared count must have its lines."""
    text = memoryview(data)[body:]
    first, at = 0, 0  # items (lines) before this element, and where they end
    columns: dict[str, tuple[np.ndarray, str]] = {}
    for element in elements:
        end, seen = _after_lines(text[at:], element.count)
        if end < 0:
            raise CloudError(f"{name}: truncated data: the header declares {element.count} items of '{element.name}', "
                             f"but only {seen} lines are left for them", "truncated")
        if element.name == "vertex" and not columns:
            n_props = len(element.props)
            values = _ascii_values(text[at:at + end], element.count * n_props, name,
                                   f"{element.count} vertices × {n_props} properties", exact=True)
            table = values.reshape(element.count, n_props)
            columns = {p.name: (table[:, i], p.dtype) for i, p in enumerate(element.props)}
        first, at = first + element.count, at + end
    return columns


def _list_rows_size(data: bytes, pos: int, element: _PlyElement, endian: str, name: str) -> int:
    """Bytes taken by the rows of a binary element with list properties, from the bytes present.

    Lists of one length in every row (triangles) are measured by arithmetic and checked with one
    strided read of their lengths; lists whose lengths vary are walked, up to MAX_VARYING_LIST_ROWS rows."""
    count, have = element.count, len(data) - pos
    sizes = [(np.dtype(p.dtype).itemsize, np.dtype(p.count_dtype).itemsize if p.count_dtype else 0) for p in element.props]
    min_row = sum(count_size if p.count_dtype else item for p, (item, count_size) in zip(element.props, sizes))
    _check_present(name, f"{count} items of '{element.name}' of at least {min_row} byte(s) each", count * min_row, have)
    if count == 0:
        return 0

    def row_at(start: int, row: int) -> tuple[int, list[tuple[int, int]]]:
        """(row size, [(offset in row, length)] of each list) of the row at ``start``."""
        offset, lists = 0, []
        for p, (item, count_size) in zip(element.props, sizes):
            if p.count_dtype is None:
                offset += item
                continue
            _check_present(name, f"item {row} of '{element.name}'", start + offset + count_size - pos, have)
            length = int(np.frombuffer(data, endian + p.count_dtype, 1, start + offset)[0])
            if length < 0:
                raise CloudError(f"{name}: item {row} of '{element.name}': list '{p.name}' has length {length}", "bad_header")
            lists.append((offset, length))
            offset += count_size + length * item
        _check_present(name, f"item {row} of '{element.name}'", start + offset - pos, have)
        return offset, lists

    stride, lists = row_at(pos, 0)
    _check_present(name, f"{count} items of '{element.name}' of {stride} bytes each (as the first one)", stride * count, have)
    uniform = True
    list_types = [p.count_dtype for p in element.props if p.count_dtype is not None]
    for (offset, length), count_dtype in zip(lists, list_types):
        lengths = np.ndarray((count,), dtype=endian + count_dtype, buffer=data, offset=pos + offset, strides=(stride,))
        uniform = uniform and bool((lengths == length).all())
    if uniform:
        return stride * count
    if count > MAX_VARYING_LIST_ROWS:
        raise CloudError(f"{name}: '{element.name}' declares {count} items whose list lengths vary, before the vertices; "
                         f"at most {MAX_VARYING_LIST_ROWS} such items are read (write the vertex element first)", "too_many")
    start = pos
    for row in range(count):
        size, _ = row_at(start, row)
        start += size
    return start - pos


def _ply_binary_columns(data: bytes, body: int, elements: list[_PlyElement], fmt: str,
                        name: str) -> dict[str, tuple[np.ndarray, str]]:
    """Vertex columns of a binary PLY: the elements before the vertices are skipped by their sizes,
    those after checked to fit in the bytes left."""
    endian = "<" if fmt == "binary_little_endian" else ">"
    pos = body
    columns: dict[str, tuple[np.ndarray, str]] = {}
    for element in elements:
        if columns:
            # after the vertices nothing is read: each element must only fit, at its smallest, in what is left
            least = sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in element.props) * element.count
            _check_present(name, f"{element.count} items of '{element.name}'", least, len(data) - pos)
            pos += least
            continue
        if element.has_lists:
            pos += _list_rows_size(data, pos, element, endian, name)
            continue
        row = np.dtype([(p.name, endian + p.dtype) for p in element.props])
        if row.itemsize > MAX_POINT_BYTES:
            raise CloudError(f"{name}: wrong PLY header: an item of '{element.name}' has {row.itemsize} bytes; "
                             f"at most {MAX_POINT_BYTES} are read", "bad_header")
        need = row.itemsize * element.count
        _check_present(name, f"{element.count} items of '{element.name}' × {row.itemsize} bytes", need, len(data) - pos)
        if element.name == "vertex":
            arr = np.frombuffer(data, dtype=row, count=element.count, offset=pos)
            columns = {p.name: (arr[p.name], p.dtype) for p in element.props}
        pos += need
    return columns


def parse_ply(data: bytes, name: str = "input", limits: ReadLimits = DEFAULT_LIMITS) -> Cloud:
    """Parse PLY bytes (ascii, binary_little_endian or binary_big_endian)."""
    lines, body = _split_header(data, name, "end_header")
    fmt, elements = _ply_header(lines, name, limits)
    if fmt == "ascii":
        columns = _ply_ascii_columns(data, body, elements, name)
    else:
        columns = _ply_binary_columns(data, body, elements, fmt, name)
    with np.errstate(invalid="ignore", over="ignore"):  # a signalling NaN in the file is just a NaN point
        pts = np.stack([np.asarray(columns[a][0], dtype=np.float64) for a in ("x", "y", "z")], axis=1)
        colors = _ply_colors(columns)
    return Cloud(pts, colors, {"source": name})


def _ply_colors(columns: dict[str, tuple[np.ndarray, str]]) -> np.ndarray | None:
    keys = [("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")]
    for ks in keys:
        if all(k in columns for k in ks):
            kind = np.dtype(columns[ks[0]][1]).kind
            scale = 255.0 if kind in "ui" and np.dtype(columns[ks[0]][1]).itemsize == 1 else (65535.0 if kind in "ui" else 1.0)
            return np.stack([np.asarray(columns[k][0], dtype=np.float64) / scale for k in ks], axis=1)
    return None


def ply_bytes(cloud: Cloud, binary: bool = True) -> bytes:
    """PLY bytes with float ``x y z`` and uchar ``red green blue`` when colours exist."""
    n = len(cloud)
    has_rgb = cloud.colors is not None
    header = f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\nelement vertex {n}\n"
    header += "property float x\nproperty float y\nproperty float z\n"
    if has_rgb:
        header += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    header += "end_header\n"
    rgb = np.clip(np.round(cloud.colors * 255), 0, 255).astype(np.uint8) if cloud.colors is not None else None
    if binary:
        row = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
                       + ([("red", "u1"), ("green", "u1"), ("blue", "u1")] if has_rgb else []))
        row["x"], row["y"], row["z"] = cloud.points.T.astype(np.float32)
        if rgb is not None:
            row["red"], row["green"], row["blue"] = rgb.T
        return header.encode() + row.tobytes()
    buf = _io.StringIO()
    for i in range(n):
        x, y, z = cloud.points[i]
        buf.write(f"{x:.7g} {y:.7g} {z:.7g}")
        if rgb is not None:
            buf.write(f" {rgb[i, 0]} {rgb[i, 1]} {rgb[i, 2]}")
        buf.write("\n")
    return header.encode() + buf.getvalue().encode()


def write_ply(path_or_file: str | Path | BinaryIO, cloud: Cloud, binary: bool = True) -> None:
    """Write a PLY file (see :func:`ply_bytes`)."""
    data = ply_bytes(cloud, binary)
    if isinstance(path_or_file, (str, Path)):
        Path(path_or_file).write_bytes(data)
    else:
        path_or_file.write(data)


def write_cloud(path: str | Path, cloud: Cloud) -> None:
    """Write by suffix: ``.pcd`` (binary) or ``.ply`` (binary)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".pcd":
        write_pcd(path, cloud)
    elif suffix == ".ply":
        write_ply(path, cloud)
    else:
        raise CloudError(f"{path}: unknown point-cloud format {suffix!r} (use .pcd or .ply)", "unknown_format")
