"""Serialising object models: one self-contained ``.npz`` blob per model.

The blob holds float32 arrays ``points``, ``colors``, ``normals`` and a UTF-8 JSON document
``meta`` (format, version, model id, label, voxel, source views with their transforms and
descriptors, grasps). The backend stores the bytes as it likes (database column, blob store) and
hands them back to :func:`model_from_bytes`.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from .builder import ModelView, ObjectModel
from .cloud import Cloud
from .descriptor import Descriptor
from .errors import ModelError
from .grasps import Grasp

FORMAT = "crowdgrasp.object_model"
VERSION = 1


def model_to_dict(model: ObjectModel) -> dict:
    """The JSON-able metadata of a model (everything but the point arrays)."""
    return {"format": FORMAT, "version": VERSION, "model_id": model.model_id, "label": model.label,
            "voxel": model.voxel, "points": len(model.cloud), "meta": model.meta,
            "views": [{"view_id": v.view_id, "transform": np.asarray(v.transform).tolist(),
                       "descriptor": v.descriptor.to_dict() if v.descriptor is not None else None}
                      for v in model.views],
            "grasps": [g.to_dict() for g in model.grasps]}


def model_to_bytes(model: ObjectModel) -> bytes:
    """Serialise a model to ``.npz`` bytes."""
    buf = io.BytesIO()
    c = model.cloud
    arrays: dict[str, np.ndarray] = {"points": c.points.astype(np.float32),
              "meta": np.frombuffer(json.dumps(model_to_dict(model)).encode(), dtype=np.uint8)}
    if c.colors is not None:
        arrays["colors"] = c.colors.astype(np.float32)
    if c.normals is not None:
        arrays["normals"] = c.normals.astype(np.float32)
    # numpy's stub cannot tell array names in **kwargs from its own allow_pickle keyword
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def model_from_bytes(data: bytes) -> ObjectModel:
    """Inverse of :func:`model_to_bytes`."""
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
        meta = json.loads(bytes(z["meta"]).decode())
        points = z["points"].astype(np.float64)
        colors = z["colors"].astype(np.float64) if "colors" in z else None
        normals = z["normals"].astype(np.float64) if "normals" in z else None
    except (OSError, ValueError, KeyError) as exc:
        raise ModelError(f"not an object model blob ({exc})") from exc
    if meta.get("format") != FORMAT or int(meta.get("version", -1)) > VERSION:
        raise ModelError(f"unsupported object model format {meta.get('format')!r} v{meta.get('version')}")
    views = [ModelView(v["view_id"], np.asarray(v["transform"]),
                       Descriptor.from_dict(v["descriptor"]) if v.get("descriptor") else None) for v in meta["views"]]
    grasps = [Grasp.from_dict(g) for g in meta["grasps"]]
    return ObjectModel(meta["model_id"], meta["label"], Cloud(points, colors, {}, normals), views, grasps,
                       float(meta["voxel"]), dict(meta.get("meta") or {}))


def save_models(directory: str | Path, models: list[ObjectModel]) -> list[Path]:
    """Write each model as ``<index>.npz`` in ``directory`` (created if needed)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, m in enumerate(models):
        p = d / f"model_{i:04d}.npz"
        p.write_bytes(model_to_bytes(m))
        paths.append(p)
    return paths


def load_models(directory: str | Path) -> list[ObjectModel]:
    """Read every ``*.npz`` model in ``directory``."""
    return [model_from_bytes(p.read_bytes()) for p in sorted(Path(directory).glob("*.npz"))]
