"""The perception benchmark (``make bench``): the paper's protocol on rendered and real data.

    .venv/bin/python -m worker.bench [--out DIR] [--data DIR] [--iterations 5] [--quick] [--skip PARTS]

1. Renders (once, cached in ``--data``) 20 views of each of the 30 scanned objects.
2. Runs the protocol — 5 iterations of random sub-sampling, half of each object's views for
   training — with Algorithm 1 models and the shortlist recogniser, on
   - the 10-object set :data:`worker.datasets.EVAL10_OBJECTS` (none of them used for tuning or
     for training the merge classifier),
   - all 30 objects (accuracy also reported on those ten),
   - the real Kinect views of ``shared/realdata/mosd_dev`` (never used for tuning);
3. runs the paper's plain baseline in the same run (every training view its own model,
   brute-force registration against all of them; on a random subset of queries, as it is slow);
4. measures the shipped merge classifiers (upright and free registrations) on labelled pairs of
   those ten objects, and the most any classifier on eqs. 1–7 reaches there (a random forest
   trained on the upright tree's training pairs, its threshold picked on the test pairs themselves);
5. measures "unknown" (open set): models of half the objects, queries from the others too, on the
   10 untuned rendered objects and on mosd_dev;
6. prints accuracy mean ± std, the confusion matrices (also written as PNG heatmaps), merge
   classifier accuracy and false-positive rate, models per object, build time, recognition
   latency p50/p95 and the speed-up over the baseline; writes everything to ``bench.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from pathlib import Path

import numpy as np

from crowdgrasp.shared_data import shared_dir

from .datasets import EVAL10_OBJECTS, TUNING_OBJECTS, load_dataset
from .evaluate import EvalConfig, calibrate_stranger_rule, evaluate, evaluate_open_set, stranger_rule_rates
from .perception.classifier import fill_missing, load_default, load_free_default, rates
from .perception.recognition import DEFAULT_STRANGER_BAR, DEFAULT_STRANGER_WEIGHT
from .render import list_objects, render_dataset

log = logging.getLogger(__name__)

REALDATA = shared_dir() / "realdata"


def heatmap(result: dict, path: Path, title: str) -> None:
    """Write the confusion matrix of an evaluation result as a PNG heatmap."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = result["confusion"]
    m = np.asarray(c["matrix"], dtype=float)
    rows = m / np.maximum(m.sum(axis=1, keepdims=True), 1)
    n = len(c["labels"])
    fig, ax = plt.subplots(figsize=(2 + 0.32 * len(c["predicted"]), 1.5 + 0.3 * n))
    ax.imshow(rows, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(c["predicted"])), c["predicted"], rotation=90, fontsize=7)
    ax.set_yticks(range(n), c["labels"], fontsize=7)
    for i in range(n):
        for j in range(len(c["predicted"])):
            if m[i, j]:
                ax.text(j, i, str(int(m[i, j])), ha="center", va="center", fontsize=6,
                        color="white" if rows[i, j] > 0.5 else "black")
    ax.set_xlabel("recognised as")
    ax.set_ylabel("actual object")
    ax.set_title(f"{title}: {100 * result['accuracy_mean']:.1f}% ± {100 * result['accuracy_std']:.1f}%", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _items(directory: Path, labels: set[str] | None = None) -> list:
    data, bad = load_dataset(directory, labels)
    for p, r in bad:
        log.warning("unreadable %s: %s", p, r)
    return [(e.path.name, e.label, c, e.up) for e, c in data]


def _accuracy_on(result: dict, labels: set[str]) -> dict:
    per_it: dict[int, list[bool]] = {}
    for q in result["queries"]:
        if q["label"] in labels:
            per_it.setdefault(q["iteration"], []).append(q["predicted"] == q["label"])
    accs = np.array([np.mean(v) for v in per_it.values()])
    return {"accuracy_mean": float(accs.mean()), "accuracy_std": float(accs.std()), "objects": len(labels)}


def classifier_on_untuned(data_dir: Path, objects: tuple[str, ...], pairs_per_object: int, seeds: list[int],
                          upright: bool) -> dict:
    """Accuracy / FPR of a shipped merge classifier (upright or free) on labelled pairs of objects it
    never saw, ``pairs_per_object`` drawn with each seed."""
    from .training import labelled_pairs, views_from_dataset

    clf = load_default() if upright else load_free_default()
    views = views_from_dataset(data_dir, objects)
    drawn = [labelled_pairs(views, pairs_per_object=pairs_per_object, seed=s, progress=True, upright=upright)[:2]
             for s in seeds]
    x, y = np.vstack([d[0] for d in drawn]), np.concatenate([d[1] for d in drawn])
    accuracy, fpr, tpr = rates(y, clf.predict(x))
    out = {"pairs": int(len(y)), "successful": int((y == 1).sum()), "accuracy": accuracy, "fpr": fpr, "tpr": tpr,
           "always_reject_accuracy": float((y == 0).mean()), "objects": list(objects)}
    if upright and clf.training_set.get("x"):
        out["ceiling"] = metrics_ceiling(np.asarray(clf.training_set["x"]), np.asarray(clf.training_set["y"]), x, y)
    return out


def metrics_ceiling(x_train: np.ndarray, y_train: np.ndarray, x: np.ndarray, y: np.ndarray,
                    max_fpr: float = 0.03) -> dict:
    """The most accurate a classifier on eqs. 1–7 gets on pairs ``(x, y)`` at ≤ ``max_fpr`` false positives,
    as far as a 300-tree random forest trained on ``(x_train, y_train)`` shows, its acceptance threshold
    picked on ``(x, y)`` themselves (so the figure is optimistic: an upper bound for the shipped tree)."""
    from sklearn.ensemble import RandomForestClassifier

    forest = RandomForestClassifier(300, min_samples_leaf=3, random_state=0, n_jobs=2).fit(fill_missing(x_train), y_train)
    p = forest.predict_proba(fill_missing(x))[:, 1]
    best = {"accuracy": float((y == 0).mean()), "fpr": 0.0, "tpr": 0.0, "threshold": 1.0}
    for th in np.unique(p):
        accuracy, fpr, tpr = rates(y, p >= th)
        if fpr <= max_fpr and accuracy > best["accuracy"]:
            best = {"accuracy": accuracy, "fpr": fpr, "tpr": tpr, "threshold": float(th)}
    return {**best, "max_fpr": max_fpr, "trees": 300}


def _cv_name(cv: dict) -> str:
    if cv.get("grouped_by") == "object":
        groups = cv.get("groups", cv["folds"])
        if groups == cv["folds"]:
            return f"CV leaving one of {groups} training objects out"
        return f"{cv['folds']}-fold CV by object, {groups} training objects"
    return f"{cv.get('folds', 5)}-fold CV over pairs, tuning objects"


def summary_line(name: str, r: dict) -> str:
    t = r["timing"]
    return (f"{name:<28} {100 * r['accuracy_mean']:5.1f}% ± {100 * r['accuracy_std']:4.1f}%  "
            f"models/object {r['models_per_object']:5.2f}  build {t['build_s']:6.1f} s  "
            f"p50 {t['recognize_ms_p50']:7.1f} ms  p95 {t['recognize_ms_p95']:7.1f} ms  ({t['queries']} queries)")


def open_set_line(name: str, o: dict) -> str:
    d, sc, dep = o["descriptor_bar"], o["score_bar"], o["deployed"]
    return (f"{name:<28} deployed rule: known recognised {100 * dep['known_recognised']:.1f}%, strangers unknown "
            f"{100 * dep['strangers_unknown']:.1f}%   (closed set {100 * o['no_bar']['known_recognised']:.1f}%)\n"
            f"{'':<28} descriptor bar {d['max_distance']} alone: known recognised {100 * d['known_recognised']:.1f}%, "
            f"strangers unknown {100 * d['strangers_unknown']:.1f}%   (score bar {sc['min_score']}: "
            f"{100 * sc['known_recognised']:.1f}% / {100 * sc['strangers_unknown']:.1f}%; no bar: "
            f"{100 * o['no_bar']['known_recognised']:.1f}% / 0%)")


def markdown(res: dict) -> str:
    """The benchmark's figures as a Markdown table (what docs/perception.md shows)."""
    names = {"sim10": "10 rendered objects (nothing tuned or trained on)", "sim30": "30 rendered objects",
             "mosd_dev": "mosd_dev: 62 real Kinect views, 7 objects"}
    lines = ["| set | method | accuracy (mean ± std) | models / object | build (s) | recognition p50 / p95 (ms) | queries |",
             "|---|---|---|---|---|---|---|"]
    for name, entry in res["runs"].items():
        for method in ("graph", "baseline"):
            if method not in entry:
                continue
            r = entry[method]
            t = r["timing"]
            label = "Algorithm 1 + shortlist" if method == "graph" else "paper's plain baseline"
            its = len(r["iterations"])
            lines.append(f"| {names.get(name, name)} | {label} ({its} it.) | {100 * r['accuracy_mean']:.1f}% ± "
                         f"{100 * r['accuracy_std']:.1f}% | {r['models_per_object']:.2f} | {t['build_s']:.1f} | "
                         f"{t['recognize_ms_p50']:.0f} / {t['recognize_ms_p95']:.0f} | {t['queries']} |")
        if "held_out" in entry:
            u = entry["held_out"]
            lines.append(f"| — of which the {u['objects']} objects nothing was tuned or trained on | Algorithm 1 + shortlist | "
                         f"{100 * u['accuracy_mean']:.1f}% ± {100 * u['accuracy_std']:.1f}% | | | | |")
        if "speedup_p50" in entry:
            lines.append(f"| — speed-up over the baseline (p50) | | {entry['speedup_p50']:.0f}× | | | | |")
    lines += ["", "| merge classifier | registration | pairs | accuracy | false positives | true positives |",
              "|---|---|---|---|---|---|"]
    for kind, cv in res["classifier_cv"].items():
        lines.append(f"| {_cv_name(cv)} | {kind} | {cv['n']} | {100 * cv['accuracy']:.1f}% | "
                     f"{100 * cv['fpr']:.1f}% | {100 * cv.get('tpr', float('nan')):.1f}% |")
    for kind, cu in res.get("classifier_untuned", {}).items():
        lines.append(f"| shipped tree on the 10 held-out objects' pairs | {kind} | {cu['pairs']} | {100 * cu['accuracy']:.1f}% "
                     f"(always-reject: {100 * cu['always_reject_accuracy']:.1f}%) | {100 * cu['fpr']:.1f}% | "
                     f"{100 * cu['tpr']:.1f}% |")
        if "ceiling" in cu:
            c = cu["ceiling"]
            lines.append(f"| ceiling: random forest, threshold picked on these pairs | {kind} | {cu['pairs']} | "
                         f"{100 * c['accuracy']:.1f}% | {100 * c['fpr']:.1f}% | {100 * c['tpr']:.1f}% |")
    if res.get("open_set"):
        lines += ["", "| unknown objects (half the objects modelled) | bar | known queries recognised | strangers answered unknown "
                      "| queries (known / strangers) |",
                  "|---|---|---|---|---|"]
        for name, o in res["open_set"].items():
            dep = o["deployed"]
            for key, bar in (("deployed", f"stranger evidence > {dep['stranger_bar']:.2f} (weight "
                                          f"{dep['stranger_weight']:g}) or descriptor distance > {dep['max_distance']} (default)"),
                             ("descriptor_bar", f"descriptor distance > {o['descriptor_bar']['max_distance']} alone"),
                             ("score_bar", f"score < {o['score_bar']['min_score']}"), ("no_bar", "none")):
                r = o[key]
                lines.append(f"| {names.get(name, name)} | {bar} | {100 * r['known_recognised']:.1f}% | "
                             f"{100 * r['strangers_unknown']:.1f}% | {r['known_queries']} / {r['stranger_queries']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="/tmp/crowdgrasp-bench/results", help="folder for bench.json, bench.md and the heatmaps")
    ap.add_argument("--data", default="/tmp/crowdgrasp-bench", help="cache folder for the rendered dataset")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-queries", type=int, default=30,
                    help="queries per baseline iteration (half that on the 30-object set)")
    ap.add_argument("--baseline-iterations", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="2 iterations, fewer baseline queries and pairs")
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: sim10,sim30,mosd,baseline,classifier,openset")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    import open3d as o3d
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    if args.quick:
        args.iterations, args.baseline_queries = 2, 15
    skip = set(filter(None, args.skip.split(",")))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(args.data) / "sim30"
    if not (data / "manifest.csv").exists():
        print(f"rendering 30 objects × 20 views into {data} ...", flush=True)
        render_dataset(data, list_objects(), 20, seed=1)
    clf = None  # the shipped pair: the upright tree for views with an up direction, the free one otherwise
    res: dict = {"machine": {"platform": platform.platform(), "python": platform.python_version(),
                             "cpus": __import__("os").cpu_count()},
                 "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "args": vars(args), "runs": {},
                 "classifier_cv": {"upright": load_default().cv, "free": load_free_default().cv}}
    sets: list[tuple[str, Path, set[str] | None]] = []
    if "sim10" not in skip:
        sets.append(("sim10", data, set(EVAL10_OBJECTS)))
    if "sim30" not in skip:
        sets.append(("sim30", data, None))
    if "mosd" not in skip and (REALDATA / "mosd_dev" / "manifest.csv").exists():
        sets.append(("mosd_dev", REALDATA / "mosd_dev", None))
    for name, directory, labels in sets:
        items = _items(directory, labels)
        print(f"\n== {name}: {len(items)} views of {len({i[1] for i in items})} objects", flush=True)
        r = evaluate(items, EvalConfig(iterations=args.iterations, seed=args.seed), clf)
        heatmap(r, out / f"confusion_{name}.png", name)
        entry = {"graph": r}
        if name == "sim30":
            entry["held_out"] = _accuracy_on(r, set(EVAL10_OBJECTS))
        if "baseline" not in skip:
            b = evaluate(items, EvalConfig(iterations=args.baseline_iterations, seed=args.seed, baseline=True,
                                           max_queries=args.baseline_queries // (2 if name == "sim30" else 1)), clf)
            heatmap(b, out / f"confusion_{name}_baseline.png", f"{name} baseline")
            entry["baseline"] = b
            entry["speedup_p50"] = b["timing"]["recognize_ms_p50"] / max(r["timing"]["recognize_ms_p50"], 1e-9)
        res["runs"][name] = entry
        print(summary_line(name, r), flush=True)
        if "baseline" in entry:
            print(summary_line(name + " baseline", entry["baseline"]), flush=True)
            print(f"{'':<28} speed-up over the baseline (p50): {entry['speedup_p50']:.1f}×", flush=True)
        if "held_out" in entry:
            u = entry["held_out"]
            print(f"{'':<28} on the {u['objects']} objects nothing was tuned or trained on: "
                  f"{100 * u['accuracy_mean']:.1f}% ± {100 * u['accuracy_std']:.1f}%")
        (out / "bench.json").write_text(json.dumps(res, indent=1, default=float))
    if "openset" not in skip:
        # the rule's constants are calibrated on the tuning objects only: show what calibration picks there
        print("\n== unknown objects (tuning objects, rule off): what calibration picks", flush=True)
        tq = evaluate_open_set(_items(data, set(TUNING_OBJECTS)), EvalConfig(iterations=args.iterations, seed=args.seed,
                                                                           stranger_bar=None), clf)["queries"]
        picked = calibrate_stranger_rule(tq, max_distance=None)
        shipped = stranger_rule_rates(tq, DEFAULT_STRANGER_WEIGHT, DEFAULT_STRANGER_BAR, max_distance=None)
        res["open_set_calibration"] = {"objects": list(TUNING_OBJECTS), **picked, "shipped": {
            "stranger_weight": DEFAULT_STRANGER_WEIGHT, "stranger_bar": DEFAULT_STRANGER_BAR, **shipped}}
        for name, rule in (("calibrated here", picked), ("shipped", res["open_set_calibration"]["shipped"])):
            print(f"{'':<28} {name}: weight {rule['stranger_weight']:g}, bar {rule['stranger_bar']:.2f}: evidence alone "
                  f"answers {100 * rule['strangers_unknown']:.1f}% of the tuning strangers unknown, loses "
                  f"{100 * rule['known_lost']:.1f}% of {rule['known_queries']} known", flush=True)
        open_sets: list[tuple[str, Path, set[str] | None]] = [("sim10", data, set(EVAL10_OBJECTS))]
        if (REALDATA / "mosd_dev" / "manifest.csv").exists():
            open_sets.append(("mosd_dev", REALDATA / "mosd_dev", None))
        res["open_set"] = {}
        for name, directory, labels in open_sets:
            print(f"\n== unknown objects ({name}): models of half the objects, queries from all", flush=True)
            o = evaluate_open_set(_items(directory, labels), EvalConfig(iterations=args.iterations, seed=args.seed), clf)
            o.pop("queries")
            res["open_set"][name] = o
            print(open_set_line(name, o), flush=True)
        (out / "bench.json").write_text(json.dumps(res, indent=1, default=float))
    if "classifier" not in skip:
        res["classifier_untuned"] = {}
        for kind in ("upright", "free"):
            print(f"\n== merge classifier ({kind} registrations) on pairs of the 10 held-out objects", flush=True)
            seeds = [args.seed] if args.quick else [args.seed, args.seed + 1, args.seed + 2]
            res["classifier_untuned"][kind] = classifier_on_untuned(data, EVAL10_OBJECTS, 12 if args.quick else 40,
                                                                    seeds, upright=kind == "upright")
    res["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    (out / "bench.json").write_text(json.dumps(res, indent=1, default=float))
    print("\n== summary")
    for name, entry in res["runs"].items():
        print(summary_line(name, entry["graph"]))
        c = entry["graph"]["confusion"]
        from .cli import format_confusion
        print(format_confusion(c["labels"], c["predicted"], c["matrix"]))
    for kind, cv in res["classifier_cv"].items():
        print(f"merge classifier, {kind} registrations ({_cv_name(cv)}, {cv['n']} pairs): "
              f"accuracy {100 * cv['accuracy']:.1f}%, false positives {100 * cv['fpr']:.1f}%")
    for kind, cu in res.get("classifier_untuned", {}).items():
        print(f"merge classifier, {kind} registrations, on {cu['pairs']} pairs of held-out objects: accuracy "
              f"{100 * cu['accuracy']:.1f}%, false positives {100 * cu['fpr']:.1f}%, true positives {100 * cu['tpr']:.1f}% "
              f"(always-reject would score {100 * cu['always_reject_accuracy']:.1f}%)")
        if "ceiling" in cu:
            c = cu["ceiling"]
            print(f"{'':<28} ceiling of eqs. 1–7 there (random forest, threshold picked on the same pairs, "
                  f"false positives ≤ {100 * c['max_fpr']:.0f}%): accuracy {100 * c['accuracy']:.1f}%, "
                  f"true positives {100 * c['tpr']:.1f}%")
    for name, o in res.get("open_set", {}).items():
        print(open_set_line(name, o))
    (out / "bench.md").write_text(markdown(res) + "\n")
    print("\n" + markdown(res))
    print(f"\nwrote {out / 'bench.json'}, {out / 'bench.md'} and the confusion heatmaps")
    return res


if __name__ == "__main__":
    main()
