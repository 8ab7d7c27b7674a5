"""Recognition latency against a growing database (``make bench``): does the index scale?

    .venv/bin/python -m worker.bench_index [--data DIR] [--queries 40] [--seed 0] [--json FILE]

Models are built (Algorithm 1) from half of each object's views, once, for the 30 rendered
objects of the benchmark's cache and the 7 real objects of ``shared/realdata/mosd_dev``; the
index is then made of the models of 10 objects, of the 30 rendered ones, of all 37, and of all 37
with every model copied under new labels to 10× and 100× the models (the copies share the
originals' clouds, so what grows is the index's work per query, not its accuracy: a copy answers
as its original). The same queries — held-out views of the 10 smallest set's objects, so every
index holds their models — are recognised against each, and the p50 / p95 latency is printed
with the growth exponent ``log(p50 ratio) / log(models ratio)`` (1 is linear growth).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from crowdgrasp.shared_data import shared_dir

from .datasets import EVAL10_OBJECTS, load_dataset
from .evaluate import split
from .perception.builder import BuildConfig, ViewItem, build_models
from .perception.cloud import Cloud
from .perception.descriptor import describe
from .perception.preprocess import remove_outliers, voxel_downsample
from .perception.recognition import IndexedModel, ModelIndex, build_index, recognize, shortlist

log = logging.getLogger(__name__)

COPY_MARK = "#"  # a copy's label: "<label>#<k>"


def with_copies(index: ModelIndex, factor: int) -> ModelIndex:
    """An index of ``factor`` × the models: each model and ``factor − 1`` copies under new labels.

    A copy shares its original's prepared cloud, k-d tree and descriptors (no extra memory for
    the clouds), so recognition against it costs what a database of that size would cost.
    """
    if factor < 1:
        raise ValueError(f"a copy factor must be at least 1, not {factor}")
    models = list(index.models)
    for k in range(1, factor):
        for m in index.models:
            copy = replace(m.model, model_id=f"{m.model.model_id}{COPY_MARK}{k}", label=f"{m.model.label}{COPY_MARK}{k}")
            models.append(IndexedModel(copy, m.prepared, m.tree, m.descriptors))
    return ModelIndex(models, index.voxel)


def original_label(label: str) -> str:
    """The label a copy was made from (the label itself for an original)."""
    return label.split(COPY_MARK)[0]


def latency_curve(indexes: list[tuple[str, ModelIndex]], queries: list[tuple[str, Cloud]], seed: int = 0) -> list[dict]:
    """Recognise every query against every index; per index its size, p50 / p95 ms, the
    descriptor stage's p50 ms and the accuracy (a copy's answer counts as its original's)."""
    rows: list[dict] = []
    for name, index in indexes:
        ms: list[float] = []
        stage_ms: list[float] = []
        right = 0
        for label, cloud in queries:
            r = recognize(cloud, index, seed=seed)
            ms.append(1000 * r.seconds)
            right += original_label(r.label) == label
            q = describe(remove_outliers(voxel_downsample(Cloud(cloud.points, cloud.colors), index.voxel)))
            t0 = time.perf_counter()
            shortlist(q, index, 3)
            stage_ms.append(1000 * (time.perf_counter() - t0))
        rows.append({"index": name, "models": len(index.models), "objects": len(index.labels),
                     "p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95)),
                     "descriptor_stage_p50_ms": float(np.percentile(stage_ms, 50)),
                     "accuracy": right / max(len(queries), 1), "queries": len(queries)})
        log.info("%s: %d models, p50 %.1f ms", name, len(index.models), rows[-1]["p50_ms"])
    base = rows[0]
    for row in rows:
        ratio = row["models"] / base["models"]
        row["growth_exponent"] = (float(np.log(row["p50_ms"] / base["p50_ms"]) / np.log(ratio))
                                  if ratio > 1 else None)
    return rows


def curve_table(rows: list[dict]) -> str:
    """The latency curve as a Markdown table."""
    lines = ["| index | objects | models | recognition p50 / p95 (ms) | descriptor stage p50 (ms) | growth exponent of p50 | accuracy |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        g = "—" if r["growth_exponent"] is None else f"{r['growth_exponent']:.2f}"
        st = f"{r['descriptor_stage_p50_ms']:.2f}"
        lines.append(f"| {r['index']} | {r['objects']} | {r['models']} | {r['p50_ms']:.0f} / {r['p95_ms']:.0f} | {st} | "
                     f"{g} | {100 * r['accuracy']:.1f}% |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="/tmp/crowdgrasp-bench", help="the benchmark's cache folder (sim30 is rendered there if missing)")
    ap.add_argument("--queries", type=int, default=40, help="held-out views recognised against each index")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the curve here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    import open3d as o3d
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    from .render import list_objects, render_dataset

    sim = Path(args.data) / "sim30"
    if not (sim / "manifest.csv").exists():
        print(f"rendering 30 objects × 20 views into {sim} ...", flush=True)
        render_dataset(sim, list_objects(), 20, seed=1)
    items = [(e.path.name, e.label, c, e.up) for e, c in load_dataset(sim)[0]]
    rendered = {it[1] for it in items}
    mosd = shared_dir() / "realdata" / "mosd_dev"
    if (mosd / "manifest.csv").exists():
        items += [(e.path.name, e.label, c, e.up) for e, c in load_dataset(mosd)[0]]
    rng = np.random.default_rng(args.seed)
    train, test = split([it[1] for it in items], 0.5, rng)
    t0 = time.perf_counter()
    models = build_models([ViewItem(items[i][2], items[i][1], (), items[i][0], up=items[i][3]) for i in train], None,
                          BuildConfig(seed=args.seed)).models
    print(f"built {len(models)} models of {len({m.label for m in models})} objects in {time.perf_counter() - t0:.0f} s",
          flush=True)
    ten = set(EVAL10_OBJECTS)
    full = build_index(models)

    def subset(labels: set[str]) -> ModelIndex:
        return ModelIndex([m for m in full.models if m.model.label in labels], full.voxel)

    held_out = [i for i in test if items[i][1] in ten]
    picked = sorted(rng.choice(held_out, min(args.queries, len(held_out)), replace=False).tolist())
    queries = [(items[i][1], items[i][2]) for i in picked]
    indexes = [("10 objects", subset(ten)), ("30 rendered objects", subset(rendered)),
               (f"all {len(full.labels)} objects", full),
               ("all, 10× the models (copies)", with_copies(full, 10)),
               ("all, 100× the models (copies)", with_copies(full, 100))]
    rows = latency_curve(indexes, queries, args.seed)
    print("\nrecognition latency against a growing index (same queries):\n" + curve_table(rows), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
