"""Reading and writing point clouds: PCD (ascii, binary, binary_compressed) and PLY.

PCD files as PCL writes them: fields ``x y z`` plus ``rgb`` or ``rgba`` packed into one 4-byte
field (type ``F`` — the uint32 bit pattern stored in a float — or ``U``), extra fields (normals,
curvature, descriptors) skipped. PLY: ``vertex`` elements with ``x y z`` and optional
``red green blue`` (uchar or float), ascii or binary of either endianness; other elements skipped.

Every malformed input raises :class:`~worker.perception.errors.CloudError` naming the problem.
Reading does not validate geometry; call :func:`worker.perception.cloud.validate` for that.
"""

from __future__ import annotations

import io as _io
import logging
import struct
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
_MAX_POINTS = 50_000_000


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


def read_cloud(source: str | Path | bytes | BinaryIO, fmt: str | None = None, name: str | None = None) -> Cloud:
    """Read a PCD or PLY cloud from a path, bytes or a binary file object.

    ``fmt`` (``"pcd"`` / ``"ply"``) overrides detection from the content.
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
        return parse_pcd(data, name)
    if fmt == "ply":
        return parse_ply(data, name)
    raise CloudError(f"{name}: unknown point-cloud format {fmt!r}", "unknown_format")


# --------------------------------------------------------------------------------------------- PCD

def _split_header(data: bytes, name: str, terminator: str) -> tuple[list[str], int]:
    """Header lines up to and including the ``terminator`` keyword, and the body offset."""
    pos = 0
    lines: list[str] = []
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise CloudError(f"{name}: header has no {terminator} line", "bad_header")
        line = data[pos:end].decode("latin-1").strip()
        pos = end + 1
        lines.append(line)
        if line.split(maxsplit=1)[:1] and line.split()[0].upper() == terminator.upper():
            return lines, pos
        if len(lines) > 200:
            raise CloudError(f"{name}: header has no {terminator} line in its first 200 lines", "bad_header")


def lzf_decompress(data: bytes, expected: int) -> bytes:
    """Decompress an LZF stream (the codec of PCD ``binary_compressed``)."""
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
                out += data[i:i + length]
                i += length
            else:
                length = ctrl >> 5
                if length == 7:
                    length += data[i]
                    i += 1
                ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
                i += 1
                length += 2
                if ref < 0:
                    raise CloudError("corrupt compressed data (back-reference before start)", "truncated")
                if ref + length <= len(out):
                    out += out[ref:ref + length]
                else:
                    for k in range(length):
                        out.append(out[ref + k])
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


def parse_pcd(data: bytes, name: str = "input") -> Cloud:
    """Parse PCD bytes (v0.5–0.7; ascii, binary or binary_compressed)."""
    lines, body = _split_header(data, name, "DATA")
    header: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    try:
        fields = header["FIELDS"]
        n_fields = len(fields)
        sizes = [int(s) for s in header.get("SIZE", ["4"] * n_fields)]
        types = [t.upper() for t in header.get("TYPE", ["F"] * n_fields)]
        counts = [int(c) for c in header.get("COUNT", ["1"] * n_fields)]
        width = int(header.get("WIDTH", header.get("POINTS", ["0"]))[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n_points = int(header.get("POINTS", [str(width * height)])[0])
        mode = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as exc:
        raise CloudError(f"{name}: wrong PCD header ({exc.__class__.__name__}: {exc})", "bad_header") from exc
    if not (len(sizes) == len(types) == len(counts) == n_fields):
        raise CloudError(
            f"{name}: wrong PCD header: FIELDS/SIZE/TYPE/COUNT have {n_fields}/{len(sizes)}/{len(types)}/{len(counts)} entries",
            "bad_header",
        )
    if n_points < 0 or n_points > _MAX_POINTS or n_points != width * height:
        raise CloudError(f"{name}: wrong PCD header: POINTS {n_points} vs WIDTH×HEIGHT {width}×{height}", "bad_header")
    for axis in ("x", "y", "z"):
        if axis not in fields:
            raise CloudError(f"{name}: wrong PCD header: no '{axis}' field", "bad_header")
    try:
        dtypes = [_PCD_TYPES[(t, s)] for t, s in zip(types, sizes)]
    except KeyError as exc:
        raise CloudError(f"{name}: wrong PCD header: unsupported TYPE/SIZE {exc.args[0]}", "bad_header") from exc

    if mode == "ascii":
        cols = sum(counts)
        text = data[body:].decode("latin-1").split()
        if len(text) < cols * n_points:
            raise CloudError(
                f"{name}: truncated data: {len(text)} values for {n_points} points × {cols} columns", "truncated"
            )
        try:
            table = np.array(text[: cols * n_points], dtype=np.float64).reshape(n_points, cols)
        except ValueError as exc:
            raise CloudError(f"{name}: non-numeric value in ascii data", "truncated") from exc
        offsets = np.cumsum([0] + counts)
        columns = {}
        for f, t, _size, off in zip(fields, types, sizes, offsets[:-1]):
            col = table[:, off]
            if f in ("rgb", "rgba"):
                # ascii PCL writes packed rgb as the float of the bit pattern, or as an integer
                col = col.astype(np.float32).view(np.uint32) if t == "F" else col.astype(np.uint32)
            columns[f] = col
    elif mode in ("binary", "binary_compressed"):
        row = np.dtype([(f"{f}__{i}", dt, (c,)) if c > 1 else (f"{f}__{i}", dt)
                        for i, (f, dt, c) in enumerate(zip(fields, dtypes, counts))])
        need = row.itemsize * n_points
        payload = data[body:]
        if mode == "binary":
            if len(payload) < need:
                raise CloudError(f"{name}: truncated data: {len(payload)} bytes for {n_points} points × {row.itemsize}", "truncated")
            arr = np.frombuffer(payload[:need], dtype=row)
            columns = {f: arr[f"{f}__{i}"] for i, f in enumerate(fields)}
        else:
            if len(payload) < 8:
                raise CloudError(f"{name}: truncated data: no compressed-size header", "truncated")
            csize, usize = struct.unpack("<II", payload[:8])
            if usize != need:
                raise CloudError(f"{name}: wrong PCD header: compressed block holds {usize} bytes, expected {need}", "bad_header")
            if len(payload) < 8 + csize:
                raise CloudError(f"{name}: truncated data: {len(payload) - 8} of {csize} compressed bytes", "truncated")
            try:
                raw = lzf_decompress(payload[8:8 + csize], usize)
            except CloudError as exc:
                raise CloudError(f"{name}: {exc}", exc.code) from exc
            # binary_compressed is column-major: all of field 0, then all of field 1, ...
            columns, pos = {}, 0
            for f, dt, c in zip(fields, dtypes, counts):
                nbytes = np.dtype(dt).itemsize * c * n_points
                col = np.frombuffer(raw[pos:pos + nbytes], dtype=dt)
                columns[f] = col.reshape(n_points, c) if c > 1 else col
                pos += nbytes
    else:
        raise CloudError(f"{name}: wrong PCD header: unknown DATA mode {mode!r}", "bad_header")

    pts = np.stack([np.asarray(columns[a], dtype=np.float64) for a in ("x", "y", "z")], axis=1)
    colors = None
    for key in ("rgb", "rgba"):
        if key in columns:
            raw_col = np.ascontiguousarray(columns[key])
            if raw_col.dtype.kind == "f" and raw_col.dtype.itemsize == 4:
                raw_col = raw_col.view(np.uint32)
            colors = _unpack_rgb(raw_col.astype(np.uint32))
            break
    if colors is None and all(k in columns for k in ("r", "g", "b")):
        scale = 255.0 if np.asarray(columns["r"]).dtype.kind in "ui" else 1.0
        colors = np.stack([np.asarray(columns[k], dtype=np.float64) / scale for k in "rgb"], axis=1)
    return Cloud(pts, colors, {"source": name, "width": width, "height": height})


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

def parse_ply(data: bytes, name: str = "input") -> Cloud:
    """Parse PLY bytes (ascii, binary_little_endian or binary_big_endian)."""
    lines, body = _split_header(data, name, "end_header")
    if not lines or lines[0] != "ply":
        raise CloudError(f"{name}: wrong PLY header: first line is not 'ply'", "bad_header")
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str, str | None]]]] = []
    try:
        for line in lines[1:]:
            parts = line.split()
            if not parts or parts[0] in ("comment", "obj_info", "end_header"):
                continue
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif parts[0] == "property":
                if parts[1] == "list":
                    elements[-1][2].append((parts[4], _PLY_TYPES[parts[3]], _PLY_TYPES[parts[2]]))
                else:
                    elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]], None))
    except (IndexError, KeyError, ValueError) as exc:
        raise CloudError(f"{name}: wrong PLY header near {line!r}", "bad_header") from exc
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CloudError(f"{name}: wrong PLY header: format {fmt!r}", "bad_header")
    vertex = next((e for e in elements if e[0] == "vertex"), None)
    if vertex is None:
        raise CloudError(f"{name}: wrong PLY header: no vertex element", "bad_header")
    names = [p[0] for p in vertex[2]]
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise CloudError(f"{name}: wrong PLY header: vertex has no '{axis}' property", "bad_header")
    n = vertex[1]
    if n < 0 or n > _MAX_POINTS:
        raise CloudError(f"{name}: wrong PLY header: {n} vertices", "bad_header")
    if fmt == "ascii":
        text = data[body:].decode("latin-1").splitlines()
        idx = 0
        columns = None
        for ename, count, props in elements:
            if ename == "vertex":
                rows = text[idx: idx + count]
                if len(rows) < count:
                    raise CloudError(f"{name}: truncated data: {len(rows)} of {count} vertices", "truncated")
                try:
                    table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64)
                except ValueError as exc:
                    raise CloudError(f"{name}: truncated or malformed vertex rows", "truncated") from exc
                if table.shape != (count, len(props)):
                    raise CloudError(f"{name}: truncated data: vertex rows shorter than the header", "truncated")
                columns = {p[0]: (table[:, i], p[1]) for i, p in enumerate(props)}
                break
            idx += count
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        pos = body
        columns = None
        for ename, count, props in elements:
            if any(p[2] is not None for p in props):
                if ename == "vertex":
                    raise CloudError(f"{name}: list properties on vertices are not supported", "bad_header")
                # a list element (faces) before the vertices: walk it
                if columns is None:
                    for _ in range(count):
                        for _pname, dt, ct in props:
                            if ct is not None:
                                k = int(np.frombuffer(data, endian + ct, 1, pos)[0])
                                pos += np.dtype(ct).itemsize + k * np.dtype(dt).itemsize
                            else:
                                pos += np.dtype(dt).itemsize
                continue
            row = np.dtype([(p[0], endian + p[1]) for p in props])
            need = row.itemsize * count
            if ename == "vertex":
                if len(data) - pos < need:
                    raise CloudError(f"{name}: truncated data: {len(data) - pos} bytes for {count} vertices × {row.itemsize}", "truncated")
                arr = np.frombuffer(data, dtype=row, count=count, offset=pos)
                columns = {p[0]: (arr[p[0]], p[1]) for p in props}
                break
            pos += need
    assert columns is not None
    pts = np.stack([np.asarray(columns[a][0], dtype=np.float64) for a in ("x", "y", "z")], axis=1)
    colors = None
    keys = [("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")]
    for ks in keys:
        if all(k in columns for k in ks):
            kind = np.dtype(columns[ks[0]][1]).kind
            scale = 255.0 if kind in "ui" and np.dtype(columns[ks[0]][1]).itemsize == 1 else (65535.0 if kind in "ui" else 1.0)
            colors = np.stack([np.asarray(columns[k][0], dtype=np.float64) / scale for k in ks], axis=1)
            break
    return Cloud(pts, colors, {"source": name})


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
