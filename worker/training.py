"""Labelled pairwise registrations from rendered views, and the default merge classifier.

The renderer records each view's object pose, so the true transform between two views of an
object is known. A candidate merge (T registered onto B) is labelled *successful* when the
registered target lies on the object's true surface in B's frame: mean distance to the surface
≤ 1 v and 90th percentile ≤ 2.5 v (``v`` the voxel size). The surface comes from the object's
mesh, so symmetric objects aligned up to their symmetry count as successes, as a person judging
the merge would see them. The metrics are those the builder computes
(:func:`worker.perception.builder.evaluate_pair`: eqs. 1–7 over the smaller cloud's points).

Bases are not only single views: to match what Algorithm 1 meets after a few merges, a base is
the union of 1–4 views placed by their true poses. A share of pairs joins views of *different*
objects (always failures), for the case of a mislabelled view.

Run ``python -m worker.training`` to regenerate ``worker/merge_classifier.json`` (it renders
the tuning objects' views first if ``--dataset`` is not given).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from .datasets import TUNING_OBJECTS, load_dataset
from .perception import classifier as clf_mod
from .perception.builder import evaluate_pair
from .perception.cloud import Cloud, concatenate, validate
from .perception.metrics import DELTA_FACTOR
from .perception.preprocess import DEFAULT_VOXEL, prepare, voxel_downsample
from .render import OBJECTS_DIR

log = logging.getLogger(__name__)


def surface_samples(name: str, n: int = 30000, objects_dir: Path = OBJECTS_DIR) -> np.ndarray:
    """Points sampled uniformly on an object's visual mesh, in the object frame."""
    import open3d as o3d
    mesh = o3d.io.read_triangle_mesh(str(Path(objects_dir) / name / "textured.obj"))
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(0)
    tri = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    return (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]


def labelled_pairs(views: dict[str, list[tuple[Cloud, np.ndarray]]], voxel: float = DEFAULT_VOXEL,
                   pairs_per_object: int = 60, cross_fraction: float = 0.2, seed: int = 0,
                   objects_dir: Path = OBJECTS_DIR, progress: bool = True) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Metric rows, labels and pair descriptions from ``views[label] = [(cloud, object_pose), ...]``."""
    rng = np.random.default_rng(seed)
    labels = sorted(views)
    surfaces = {lab: surface_samples(lab, objects_dir=objects_dir) for lab in labels}
    prepared = {lab: [prepare(validate(c, name=lab), voxel) for c, _ in views[lab]] for lab in labels}
    rows, ys, info = [], [], []
    jobs = []
    for lab in labels:
        n = len(views[lab])
        for _ in range(pairs_per_object):
            if rng.random() < cross_fraction:
                other = labels[int(rng.integers(len(labels)))]
                if other == lab:
                    continue
                jobs.append((lab, [int(rng.integers(n))], other, int(rng.integers(len(views[other])))))
            else:
                k = int(rng.integers(1, 5))
                members = rng.choice(n, size=min(k + 1, n), replace=False).tolist()
                jobs.append((lab, members[:-1], lab, members[-1]))
    for lab, base_ids, tlab, tid in tqdm(jobs, desc="pairs", disable=not progress):
        pose0 = views[lab][base_ids[0]][1]
        if len(base_ids) == 1:
            base = prepared[lab][base_ids[0]]
        else:
            parts = [prepared[lab][i].cloud.transformed(pose0 @ np.linalg.inv(views[lab][i][1])) for i in base_ids]
            base = prepare(voxel_downsample(concatenate(parts), voxel), voxel, outliers=False)
        target = prepared[tlab][tid]
        reg, m, _ = evaluate_pair(target, base, None, DELTA_FACTOR * voxel, seed=int(rng.integers(1 << 30)))
        if tlab != lab:
            ok, mean_d, p90 = False, float("nan"), float("nan")
        else:
            surf = (surfaces[lab] @ pose0[:3, :3].T) + pose0[:3, 3]
            d, _ = cKDTree(surf).query(target.cloud.transformed(reg.transformation).points)
            mean_d, p90 = float(d.mean()), float(np.percentile(d, 90))
            ok = mean_d <= voxel and p90 <= 2.5 * voxel
        rows.append(m.as_vector())
        ys.append(int(ok))
        info.append({"base": lab, "base_views": base_ids, "target": tlab, "target_view": tid,
                     "surface_mean": mean_d, "surface_p90": p90, "fitness": reg.fitness})
    return np.array(rows), np.array(ys), info


def views_from_dataset(directory: str | Path, objects: tuple[str, ...] | None = None) -> dict[str, list[tuple[Cloud, np.ndarray]]]:
    data, _ = load_dataset(directory, set(objects) if objects else None)
    out: dict[str, list[tuple[Cloud, np.ndarray]]] = {}
    for e, c in data:
        pose = e.object_pose
        if pose is None:
            raise ValueError(f"{e.path}: the manifest has no object_pose column (render the dataset)")
        out.setdefault(e.label, []).append((c, pose))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Train the default merge classifier from rendered tuning objects.")
    ap.add_argument("--dataset", help="a rendered dataset folder of the tuning objects (rendered if absent)")
    ap.add_argument("--out", default=str(clf_mod.DEFAULT_PATH))
    ap.add_argument("--pairs-per-object", type=int, default=60)
    ap.add_argument("--max-fpr", type=float, default=0.03)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    ds = args.dataset
    if ds is None or not (Path(ds) / "manifest.csv").exists():
        from .render import render_dataset
        ds = ds or "/tmp/crowdgrasp-tuning"
        render_dataset(ds, list(TUNING_OBJECTS), 20, seed=100)
    views = views_from_dataset(ds, TUNING_OBJECTS)
    x, y, info = labelled_pairs(views, pairs_per_object=args.pairs_per_object, seed=args.seed)
    log.info("%d pairs, %d successful", len(y), int(y.sum()))
    model = clf_mod.train(x, y, max_fpr=args.max_fpr, seed=args.seed,
                          provenance={"source": "rendered views of the tuning objects (worker.datasets.TUNING_OBJECTS)",
                                      "objects": list(TUNING_OBJECTS), "render_seed": 100, "views_per_object": 20,
                                      "voxel": DEFAULT_VOXEL, "label_rule": "surface mean <= 1 v and p90 <= 2.5 v",
                                      "pairs": info})
    model.save(args.out)
    print(model.describe())
    print(f"cv accuracy {model.cv['accuracy']:.3f}  fpr {model.cv['fpr']:.3f}  tpr {model.cv['tpr']:.3f}  n {len(y)}")


if __name__ == "__main__":
    main()
