"""``crowdgrasp evaluate`` and ``crowdgrasp dataset render`` (loaded lazily by crowdgrasp.cli)."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import click

log = logging.getLogger(__name__)


def _load_items(directory: str) -> tuple[list, list]:
    from .datasets import load_dataset

    data, bad = load_dataset(directory)
    return [(str(e.path.relative_to(Path(directory))), e.label, c, e.up) for e, c in data], bad


def _load_truth(directory: str, items: list) -> dict | None:
    """The renderer's ground truth per view (true pose, rest pose) when the manifest has it for every
    readable view (``crowdgrasp dataset render`` writes it), else None."""
    from .datasets import read_manifest
    from .render import truth_from_manifest

    rows = {str(e.path.relative_to(Path(directory))): e.row for e in read_manifest(directory)}
    truth = truth_from_manifest([(item[0], rows[item[0]]) for item in items if item[0] in rows])
    return truth if truth and len(truth) == len(items) else None


def format_confusion(labels: list[str], predicted: list[str], matrix: list[list[int]]) -> str:
    """The confusion matrix as a text table (rows: actual, columns: predicted)."""
    short = [p[:6] for p in predicted]
    w = max(len(label) for label in labels) + 1
    lines = [" " * w + " ".join(f"{s:>6}" for s in short)]
    for lab, row in zip(labels, matrix):
        lines.append(f"{lab:<{w}}" + " ".join(f"{v:>6}" for v in row))
    return "\n".join(lines)


@click.command("evaluate")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--iterations", default=5, show_default=True, help="Random sub-sampling iterations.")
@click.option("--train-fraction", default=0.5, show_default=True, help="Share of each object's views used for training.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--json", "json_out", type=click.Path(dir_okay=False), help="Write the full result document here.")
@click.option("--baseline", is_flag=True, help="The paper's plain baseline: every training view its own model, brute force.")
@click.option("--classifier", type=click.Path(exists=True, dir_okay=False),
              help="Merge classifier JSON for every pair (default: the shipped upright and free trees).")
@click.option("--alpha", default=0.5, show_default=True, help="Weight of distance error against colour error in s_err.")
@click.option("--open-set", "open_set", is_flag=True,
              help="Also model half of the objects (a seeded draw) and query the others too: how often strangers "
                   "are answered \"unknown\" and known objects still recognised.")
def evaluate(directory: str, iterations: int, train_fraction: float, seed: int, json_out: str | None,
             baseline: bool, classifier: str | None, alpha: float, open_set: bool = False) -> None:
    """Run the paper's protocol on the dataset folder DIRECTORY.

    Per object, a random TRAIN_FRACTION of the views builds the models (Algorithm 1), the rest is
    recognised; repeated ITERATIONS times. Prints accuracy mean ± std, the confusion matrix,
    models per object and timings. An object with too few views for a training and a test view
    (fewer than 2) is left out, and said so; with no object left it exits 1 with the reason.
    """
    from .evaluate import EvalConfig, EvaluationRefused
    from .evaluate import evaluate as run
    from .perception.classifier import MergeClassifier
    from .perception.errors import PerceptionError

    if not 0 < train_fraction < 1:
        raise click.BadParameter("must be between 0 and 1", param_hint="--train-fraction")
    try:
        items, bad = _load_items(directory)
        clf = MergeClassifier.load(classifier) if classifier else None  # None: the shipped pair
    except PerceptionError as exc:
        raise click.ClickException(str(exc)) from exc
    for path, reason in bad:
        click.echo(f"skipped {path}: {reason}", err=True)
    if not items:
        raise click.ClickException(f"{directory}: no readable clouds")
    try:
        res = run(items, EvalConfig(iterations=iterations, train_fraction=train_fraction, seed=seed,
                                    baseline=baseline, alpha=alpha), clf, truth=_load_truth(directory, items))
    except EvaluationRefused as exc:  # no test view: no accuracy to print
        raise click.ClickException(f"{directory}: {exc}") from exc
    for left in res["left_out"]:
        click.echo(f"left out {left['reason']}", err=True)
    res["unreadable"] = [{"view": p, "reason": r} for p, r in bad]
    t = res["timing"]
    click.echo(f"accuracy {100 * res['accuracy_mean']:.1f}% ± {100 * res['accuracy_std']:.1f}% over "
               f"{iterations} iterations ({res['objects']} objects, {res['views']} views, {res['test_views']} "
               f"test views, {res['method']})")
    click.echo(f"models per object {res['models_per_object']:.2f}; build {t['build_s']:.1f} s; "
               f"recognition p50 {t['recognize_ms_p50']:.0f} ms, p95 {t['recognize_ms_p95']:.0f} ms")
    if "models_per_rest_pose" in res:
        click.echo(f"models per rest pose {res['models_per_rest_pose']:.2f}; wrong merges "
                   f"{100 * res['wrong_merge_rate']:.1f}% of {res['merges_judged']} (renderer's ground truth)")
    c = res["confusion"]
    click.echo(format_confusion(c["labels"], c["predicted"], c["matrix"]))
    if open_set:
        from .evaluate import evaluate_open_set

        try:
            o = evaluate_open_set(items, EvalConfig(iterations=iterations, train_fraction=train_fraction, seed=seed,
                                                    alpha=alpha), clf)
        except ValueError as exc:
            raise click.ClickException(f"--open-set: {exc}") from exc
        res["open_set"] = o["open_set"]
        res["open_set_detail"] = {k: v for k, v in o.items() if k != "queries"}
        d = o["deployed"]
        click.echo(f"open set (half of the {o['objects']} objects modelled, {o['iterations']} draws): known queries "
                   f"recognised {100 * d['known_recognised']:.1f}% of {d['known_queries']}, strangers answered "
                   f"unknown {100 * d['strangers_unknown']:.1f}% of {d['stranger_queries']}")
    if json_out:
        Path(json_out).write_text(json.dumps(res, indent=1))
        click.echo(f"wrote {json_out}", err=True)


@click.command("render")
@click.argument("directory", type=click.Path(file_okay=False))
@click.option("--objects", help="Comma-separated object names (default: all in the objects folder).")
@click.option("--views", default=20, show_default=True, help="Views per object.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--objects-dir", type=click.Path(exists=True, file_okay=False), help="Folder of scanned objects.")
def render_dataset(directory: str, objects: str | None, views: int, seed: int, objects_dir: str | None) -> None:
    """Render segmented Kinect views of scanned objects on a table into DIRECTORY (dataset folder format)."""
    from .render import OBJECTS_DIR, list_objects
    from .render import render_dataset as render

    odir = Path(objects_dir) if objects_dir else OBJECTS_DIR
    names = [o.strip() for o in objects.split(",")] if objects else list_objects(odir)
    unknown = sorted(set(names) - set(list_objects(odir)))
    if unknown:
        raise click.ClickException(f"unknown objects: {', '.join(unknown)} (see {odir})")
    out = render(directory, names, views, seed=seed, objects_dir=odir)
    click.echo(f"wrote {out / 'manifest.csv'}")


if __name__ == "__main__":  # pragma: no cover
    evaluate(sys.argv[1:])
