"""Point-cloud files (PCD and PLY) parsed and written with NumPy only.

The web process validates every upload with this module, so it must stay light: no Open3D here.
PCD: ASCII, binary and binary_compressed (LZF), as PCL writes them; colour as packed ``rgb``/``rgba``
(float or uint) or separate ``r g b`` fields. PLY: ASCII and binary, vertex colours red/green/blue.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np


class CloudFormatError(ValueError):
    """The bytes are not a usable point cloud; the message says why, for the uploader."""


@dataclass(frozen=True)
class Cloud:
    points: np.ndarray  # (N, 3) float64, metres
    colors: np.ndarray | None  # (N, 3) uint8, or None when the file has no colour

    def __len__(self) -> int:
        return int(self.points.shape[0])


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
              ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("U", 8): "u8", ("I", 8): "i8"}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def sniff_format(data: bytes, filename: str | None = None) -> str:
    if not data:
        raise CloudFormatError("the cloud file is empty")
    head = data[:64].lstrip()
    if head.startswith(b"ply"):
        return "ply"
    if head.startswith((b"# .PCD", b"VERSION", b"FIELDS")) or b"\nFIELDS" in data[:2048]:
        return "pcd"
    if filename and filename.lower().endswith((".pcd", ".ply")):
        raise CloudFormatError(f"{filename}: the header is not a valid {filename.rsplit('.', 1)[-1].upper()} header")
    raise CloudFormatError("unknown cloud format: expected a PCD or PLY file")


def read_cloud(data: bytes, filename: str | None = None) -> Cloud:
    """Parse PCD or PLY bytes; NaN points (organised clouds) are dropped."""
    fmt = sniff_format(data, filename)
    cloud = _read_pcd(data) if fmt == "pcd" else _read_ply(data)
    finite = np.isfinite(cloud.points).all(axis=1)
    if not finite.all():
        cloud = Cloud(cloud.points[finite], None if cloud.colors is None else cloud.colors[finite])
    return cloud


# --- PCD ---------------------------------------------------------------------------------------

def _read_pcd(data: bytes) -> Cloud:
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        newline = data.find(b"\n", offset)
        if newline < 0:
            raise CloudFormatError("PCD header has no DATA line")
        line = data[offset:newline].decode("ascii", "replace").strip()
        offset = newline + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise CloudFormatError(f"PCD header lacks {key}")
    fields = header["FIELDS"]
    try:
        sizes = [int(s) for s in header["SIZE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header.get("WIDTH", ["0"])[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n_points = int(header.get("POINTS", [str(width * height)])[0])
    except ValueError as exc:
        raise CloudFormatError(f"PCD header has a non-numeric SIZE/COUNT/WIDTH/HEIGHT/POINTS: {exc}") from exc
    types = header["TYPE"]
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise CloudFormatError("PCD header: FIELDS, SIZE, TYPE and COUNT have different lengths")
    if not {"x", "y", "z"} <= set(fields):
        raise CloudFormatError("PCD has no x y z fields")
    if n_points < 0 or n_points > 50_000_000:
        raise CloudFormatError(f"PCD header declares an implausible POINTS {n_points}")
    dtype_parts = []
    for name, size, typ, count in zip(fields, sizes, types, counts):
        base = _PCD_TYPES.get((typ.upper(), size))
        if base is None:
            raise CloudFormatError(f"PCD field {name}: unsupported TYPE {typ} with SIZE {size}")
        dtype_parts.append((name if name != "_" else f"_pad{len(dtype_parts)}", "<" + base, (count,) if count > 1 else ()))
    dtype = np.dtype(dtype_parts)
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    body = data[offset:]
    if mode == "ascii":
        records = _pcd_ascii(body, dtype, fields, counts, n_points)
    elif mode == "binary":
        need = n_points * dtype.itemsize
        if len(body) < need:
            raise CloudFormatError(f"PCD binary data is truncated: {len(body)} of {need} bytes")
        records = np.frombuffer(body[:need], dtype=dtype, count=n_points)
    elif mode == "binary_compressed":
        records = _pcd_compressed(body, dtype, n_points)
    else:
        raise CloudFormatError(f"PCD DATA mode {mode!r} is not ascii, binary or binary_compressed")
    return _cloud_from_records(records, fields)


def _pcd_ascii(body: bytes, dtype: np.dtype, fields: list[str], counts: list[int], n_points: int) -> np.ndarray:
    rows = [line.split() for line in body.decode("ascii", "replace").splitlines() if line.strip()]
    columns = sum(counts)
    if len(rows) < n_points:
        raise CloudFormatError(f"PCD ASCII data is truncated: {len(rows)} of {n_points} points")
    rows = rows[:n_points]
    if any(len(r) != columns for r in rows):
        raise CloudFormatError(f"PCD ASCII data: some rows do not have {columns} values")
    values = np.array(rows, dtype=object)
    records = np.zeros(n_points, dtype=dtype)
    col = 0
    for name, count in zip(dtype.names or (), counts):
        chunk = values[:, col:col + count]
        col += count
        target = records[name]
        try:
            if target.dtype.kind == "f":
                parsed = chunk.astype(np.float64)
            else:
                # PCL writes packed uint rgb as an integer, packed float rgb as its float spelling.
                parsed = np.array([[_ascii_int_or_float_bits(v, target.dtype) for v in r] for r in chunk])
        except ValueError as exc:
            raise CloudFormatError(f"PCD ASCII field {name}: {exc}") from exc
        records[name] = parsed.reshape(target.shape)
    return records


def _ascii_int_or_float_bits(text: str, dtype: np.dtype) -> int:
    try:
        return int(text)
    except ValueError:
        return int(np.array([float(text)], dtype="<f4").view("<u4")[0])


def _pcd_compressed(body: bytes, dtype: np.dtype, n_points: int) -> np.ndarray:
    if len(body) < 8:
        raise CloudFormatError("PCD binary_compressed data is truncated (no size header)")
    compressed_size, uncompressed_size = struct.unpack("<II", body[:8])
    if compressed_size > len(body) - 8:
        raise CloudFormatError(f"PCD binary_compressed data is truncated: {len(body) - 8} of {compressed_size} bytes")
    if uncompressed_size != n_points * dtype.itemsize:
        raise CloudFormatError("PCD binary_compressed: uncompressed size does not match POINTS × point size")
    raw = lzf_decompress(body[8:8 + compressed_size], uncompressed_size)
    # The compressed layout is column-major: all values of field 1, then field 2, ...
    records = np.zeros(n_points, dtype=dtype)
    pos = 0
    for name in dtype.names or ():
        field_dtype = dtype.fields[name][0]  # type: ignore[index]
        size = field_dtype.itemsize * n_points
        records[name] = np.frombuffer(raw[pos:pos + size], dtype=field_dtype.base).reshape(records[name].shape)
        pos += size
    return records


def lzf_decompress(src: bytes, expected: int) -> bytes:
    """LibLZF decompression (the codec PCL uses for binary_compressed)."""
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if i + length > n:
                raise CloudFormatError("PCD binary_compressed data is corrupt (literal past end)")
            out += src[i:i + length]
            i += length
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise CloudFormatError("PCD binary_compressed data is corrupt (truncated back-reference)")
            length += src[i]
            i += 1
        if i >= n:
            raise CloudFormatError("PCD binary_compressed data is corrupt (truncated back-reference)")
        ref = len(out) - ((ctrl & 0x1F) << 8) - src[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise CloudFormatError("PCD binary_compressed data is corrupt (reference before start)")
        if ref + length <= len(out):
            out += out[ref:ref + length]
        else:  # overlapping copy repeats the pattern byte by byte
            for k in range(length):
                out.append(out[ref + k])
        if len(out) > expected:
            break
    if len(out) != expected:
        raise CloudFormatError(f"PCD binary_compressed data decompressed to {len(out)} bytes, expected {expected}")
    return bytes(out)


def _cloud_from_records(records: np.ndarray, fields: list[str]) -> Cloud:
    points = np.column_stack([records["x"], records["y"], records["z"]]).astype(np.float64)
    colors = None
    for packed in ("rgb", "rgba"):
        if packed in fields:
            raw = np.ascontiguousarray(records[packed]).reshape(-1)
            bits = raw.view("<u4") if raw.dtype.itemsize == 4 else raw.astype("<u4")
            colors = np.column_stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF]).astype(np.uint8)
            break
    else:
        if {"r", "g", "b"} <= set(fields):
            colors = np.column_stack([records["r"], records["g"], records["b"]]).astype(np.uint8)
    return Cloud(points, colors)


def write_pcd(cloud: Cloud) -> bytes:
    """Binary PCD, fields x y z (and packed float rgb when the cloud has colour), as PCL writes it."""
    n = len(cloud)
    if cloud.colors is not None:
        rgb = (cloud.colors[:, 0].astype("<u4") << 16) | (cloud.colors[:, 1].astype("<u4") << 8) | cloud.colors[:, 2]
        records = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
        records["rgb"] = rgb
        fields, sizes, types = "x y z rgb", "4 4 4 4", "F F F F"
    else:
        records = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
        fields, sizes, types = "x y z", "4 4 4", "F F F"
    records["x"], records["y"], records["z"] = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {' '.join('1' * len(fields.split()))}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    return header.encode("ascii") + records.tobytes()


# --- PLY ---------------------------------------------------------------------------------------

def _read_ply(data: bytes) -> Cloud:
    end = data.find(b"end_header")
    if end < 0:
        raise CloudFormatError("PLY header has no end_header line")
    body_start = data.find(b"\n", end) + 1
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str | None, str]]]] = []
    for line in lines[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            fmt = parts[1] if len(parts) > 1 else None
        elif parts[0] == "element":
            try:
                elements.append((parts[1], int(parts[2]), []))
            except (IndexError, ValueError) as exc:
                raise CloudFormatError(f"PLY header: bad element line {line!r}") from exc
        elif parts[0] == "property" and elements:
            if len(parts) >= 5 and parts[1] == "list":
                elements[-1][2].append((parts[4], parts[2], parts[3]))
            elif len(parts) >= 3:
                elements[-1][2].append((parts[2], None, parts[1]))
            else:
                raise CloudFormatError(f"PLY header: bad property line {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CloudFormatError(f"PLY format {fmt!r} is not ascii or binary")
    endian = ">" if fmt == "binary_big_endian" else "<"
    body = data[body_start:]
    offset = 0
    for name, count, props in elements:
        if any(p[1] is not None for p in props) and name != "vertex":
            if fmt == "ascii":
                offset = _skip_ascii_rows(body, offset, count)
                continue
            raise CloudFormatError(f"PLY element {name!r} with list properties comes before the vertices")
        try:
            dtype = np.dtype([(p[0], endian + _PLY_TYPES[p[2]]) for p in props])
        except KeyError as exc:
            raise CloudFormatError(f"PLY element {name!r}: unknown property type {exc}") from exc
        if name != "vertex":
            offset = _skip_ascii_rows(body, offset, count) if fmt == "ascii" else offset + dtype.itemsize * count
            continue
        if any(p[1] is not None for p in props):
            raise CloudFormatError("PLY vertex element has list properties")
        names = dtype.names or ()
        if not {"x", "y", "z"} <= set(names):
            raise CloudFormatError("PLY vertices have no x y z properties")
        if fmt == "ascii":
            text_rows = body[offset:].decode("ascii", "replace").splitlines()[:count]
            if len(text_rows) < count:
                raise CloudFormatError(f"PLY ASCII vertex data is truncated: {len(text_rows)} of {count} vertices")
            try:
                table = np.array([r.split()[:len(names)] for r in text_rows], dtype=np.float64)
            except ValueError as exc:
                raise CloudFormatError(f"PLY ASCII vertex data: {exc}") from exc
            records = np.zeros(count, dtype=dtype)
            for k, field in enumerate(names):
                records[field] = table[:, k]
        else:
            need = dtype.itemsize * count
            if len(body) - offset < need:
                raise CloudFormatError(f"PLY binary vertex data is truncated: {len(body) - offset} of {need} bytes")
            records = np.frombuffer(body[offset:offset + need], dtype=dtype, count=count)
        points = np.column_stack([records["x"], records["y"], records["z"]]).astype(np.float64)
        colors = None
        for r, g, b in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
            if {r, g, b} <= set(names):
                stacked = np.column_stack([records[r], records[g], records[b]])
                if stacked.dtype.kind == "f":  # some writers store colour as 0..1 floats
                    stacked = np.clip(stacked * 255.0 + 0.5, 0, 255)
                colors = stacked.astype(np.uint8)
                break
        return Cloud(points, colors)
    raise CloudFormatError("PLY has no vertex element")


def _skip_ascii_rows(body: bytes, offset: int, count: int) -> int:
    for _ in range(count):
        nxt = body.find(b"\n", offset)
        if nxt < 0:
            raise CloudFormatError("PLY ASCII data is truncated")
        offset = nxt + 1
    return offset


def write_ply(cloud: Cloud) -> bytes:
    """Binary little-endian PLY with uchar vertex colours when the cloud has them."""
    n = len(cloud)
    parts = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cloud.colors is not None:
        parts += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    records = np.zeros(n, dtype=parts)
    records["x"], records["y"], records["z"] = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    props = "property float x\nproperty float y\nproperty float z\n"
    if cloud.colors is not None:
        records["red"], records["green"], records["blue"] = cloud.colors[:, 0], cloud.colors[:, 1], cloud.colors[:, 2]
        props += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n{props}end_header\n"
    return header.encode("ascii") + records.tobytes()
