"""``crowdgrasp grasp-eval``: the scripted crowd, the build and the trials, against the platform over REST.

1. **The crowd's records.** The scripted participant picks each object (:mod:`.crowd`); the successful
   picks become grasp records of the platform (``crowdgrasp dataset import`` on its data folder).
2. **The models.** ``POST /model-builds`` (Algorithm 1 on the platform's worker).
3. **The trials.** Every grasp from ``POST /api/v1/recognitions``, every outcome to
   ``POST /models/{id}/grasp-outcomes`` with the robot's token (:mod:`.trials`).

The physics runs without real time (as fast as the CPU steps it); what costs is the 640x480 Kinect
render (pybullet TinyRenderer, ~140 ms a frame) and the registrations.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click
import numpy as np

from bench.grasp_eval.config import DEFAULT_OBJECTS, GraspEvalConfig, choose_objects
from bench.grasp_eval.crowd import CrowdRecord, crowd_picks, random_placement, write_dataset
from bench.grasp_eval.platform import Platform, PlatformError, running_platform, started_platform
from bench.grasp_eval.report import format_table, report
from bench.grasp_eval.rig import rig_for
from bench.grasp_eval.trials import run_trials
from robot_bridge.config import default_objects_dir

log = logging.getLogger(__name__)


@contextmanager
def platform_for(root: Path, api: str | None) -> Iterator[Platform]:
    """The platform started on ``root / "data"``, or the one at ``api`` (token and login from the environment)."""
    if api is None:
        with started_platform(root / "data") as platform:
            yield platform
        return
    token, email = os.environ.get("CROWDGRASP_ROBOT_TOKEN"), os.environ.get("CROWDGRASP_EMAIL")
    password = os.environ.get("CROWDGRASP_PASSWORD")
    if not token or not email or not password:
        raise click.UsageError("--api needs CROWDGRASP_ROBOT_TOKEN (the robot's token: outcomes) and CROWDGRASP_EMAIL "
                               "with CROWDGRASP_PASSWORD (a staff login: recognitions and the build)")
    with running_platform(api, token, email, password) as platform:
        yield platform


def evaluate_grasping(config: GraspEvalConfig, data_dir: Path | None = None, reuse: bool = False,
                      api: str | None = None) -> dict[str, Any]:
    """The whole evaluation; returns the report (the ``--json`` document).

    With ``data_dir`` the platform's data (database, blobs), the crowd dataset and the crowd's counts
    (``crowd.json``) stay there; with ``reuse`` too, the trials alone run against what an earlier run
    kept there (its models with the outcomes fed back so far), on the placements that run drew for the
    same seed. With ``api`` the trials run against that platform's models (the crowd and the build
    need a platform grasp-eval starts, whose data folder it imports into).
    """
    t0 = time.perf_counter()
    objects_dir = config.objects_dir or default_objects_dir()
    chosen = choose_objects(config, objects_dir)
    rng = np.random.default_rng(config.seed)
    with tempfile.TemporaryDirectory(prefix="crowdgrasp-grasp-eval-") as scratch:
        root = data_dir or Path(scratch)
        with platform_for(root, api) as platform:
            crowd_seconds = 0.0
            if reuse or api is not None:
                crowd, build = kept_crowd(root, chosen) if reuse else models_there(platform, chosen)
                for counts in crowd.values():  # the draws the crowd's placements took in that run
                    for _ in range(int(counts.get("attempts", 0))):
                        random_placement(rng)
            else:
                crowd, build, crowd_seconds = crowd_and_build(chosen, config, rng, platform, root)
            trials = run_trials(chosen, platform, config, rng, crowd)
    return report(trials, crowd, build, config, seconds=time.perf_counter() - t0, crowd_seconds=crowd_seconds)


def crowd_and_build(chosen: list[Path], config: GraspEvalConfig, rng: np.random.Generator, platform: Platform, root: Path
                    ) -> tuple[dict[str, dict[str, Any]], dict[str, Any], float]:
    """The scripted crowd's picks of every object, imported and built into models through the platform:
    (the crowd's counts per object, the build's result, the crowd's seconds)."""
    t0 = time.perf_counter()
    records: list[CrowdRecord] = []
    crowd: dict[str, dict[str, Any]] = {}
    for number, object_dir in enumerate(chosen):
        with rig_for(object_dir, config.seed + number) as rig:
            picked, attempts = crowd_picks(rig, config.crowd_picks, rng)
            poses = rig.rest_poses
        records.extend(picked)
        crowd[object_dir.name] = {"attempts": attempts, "records": len(picked),
                                  "records_per_rest_pose": [sum(r.rest == pose for r in picked) for pose in range(poses)]}
        log.info("crowd: %s picked %d of %d times (per rest pose: %s)", object_dir.name, len(picked), attempts,
                 crowd[object_dir.name]["records_per_rest_pose"])
    crowd_seconds = time.perf_counter() - t0
    if not records:
        raise RuntimeError("the scripted crowd picked none of the objects: no grasp records to build models from")
    write_dataset(records, root / "crowd-dataset")
    platform.import_records(root / "crowd-dataset")
    build = platform.build()
    (root / "crowd.json").write_text(json.dumps({"crowd": crowd, "models": build.get("models")}))
    return crowd, build, crowd_seconds


def kept_crowd(root: Path, chosen: list[Path]) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """The crowd's counts and the build's model count an earlier run kept in ``root``."""
    path = root / "crowd.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no kept run to reuse (run with --keep {root} first)")
    kept = json.loads(path.read_text())
    missing = [d.name for d in chosen if d.name not in kept["crowd"]]
    if missing:
        raise ValueError(f"the run kept in {root} has no crowd records of {', '.join(missing)}")
    return {d.name: kept["crowd"][d.name] for d in chosen}, {"models": kept.get("models")}


def models_there(platform: Platform, chosen: list[Path]) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """A running platform's global models of the chosen objects (no crowd counts: every object is tried)."""
    labels = [m["label"] for m in platform.models() if m.get("study_id") is None]
    missing = [d.name for d in chosen if d.name not in labels]
    if missing:
        raise ValueError(f"the platform has no models of {', '.join(missing)}: build them there first")
    return {d.name: {"records": sum(label == d.name for label in labels)} for d in chosen}, {"models": len(labels)}


@click.command("grasp-eval")
@click.option("--objects", type=click.IntRange(1, len(DEFAULT_OBJECTS)), default=GraspEvalConfig.objects, show_default=True,
              help="How many objects (the first of a fixed list of objects the PR2's gripper fits).")
@click.option("--trials", type=click.IntRange(1), default=GraspEvalConfig.trials, show_default=True,
              help="Placements per object; the recognised grasp and both baselines each try every one.")
@click.option("--seed", type=int, default=GraspEvalConfig.seed, show_default=True, help="Seeds the placements.")
@click.option("--crowd-picks", type=click.IntRange(1), default=GraspEvalConfig.crowd_picks, show_default=True,
              help="The scripted participant's picks per object (their records build the models).")
@click.option("--no-feedback", is_flag=True, help="Do not feed executed grasps' outcomes back into the ranking.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the report here as JSON.")
@click.option("--keep", "keep_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Keep the platform's data folder and the crowd dataset in this folder (default: a temporary one).")
@click.option("--reuse", is_flag=True,
              help="With --keep: skip the crowd and the build, run the trials against the models kept there.")
@click.option("--api", "api_url", default=None, metavar="URL",
              help="Run the trials against this running platform's models (CROWDGRASP_ROBOT_TOKEN, CROWDGRASP_EMAIL "
                   "and CROWDGRASP_PASSWORD from the environment) instead of starting one.")
def grasp_eval_command(objects: int, trials: int, seed: int, crowd_picks: int, no_feedback: bool, json_out: Path | None,
                       keep_dir: Path | None, reuse: bool, api_url: str | None) -> None:
    """Recognise, then grasp: the simulated PR2 picks objects up with the grasps POST /recognitions returns
    (and two baselines), a client of the platform."""
    config = GraspEvalConfig(objects=objects, trials=trials, seed=seed, crowd_picks=crowd_picks, feedback=not no_feedback)
    logging.getLogger("httpx").setLevel(logging.WARNING)  # a line per request would drown the trials' log
    if reuse and keep_dir is None:
        raise click.UsageError("--reuse needs --keep DIR (the folder an earlier run kept)")
    if api_url is not None and (reuse or keep_dir is not None):
        raise click.UsageError("--api runs against that platform's data: it cannot go with --keep or --reuse")
    try:
        result = evaluate_grasping(config, keep_dir.resolve() if keep_dir else None, reuse, api_url)
    except (FileNotFoundError, ValueError, RuntimeError, PlatformError) as exc:
        raise click.ClickException(str(exc)) from exc
    for line in format_table(result):
        click.echo(line)
    click.echo(f"({result['trials']} trials, {result['seconds']:.0f} s; grasps from {result['grasps_from']})", err=True)
    if json_out is not None:
        json_out.write_text(json.dumps(result, indent=2))


def main() -> None:
    """``python -m bench.grasp_eval`` (the ``make bench`` entry): the default run, its table printed."""
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    grasp_eval_command.main(standalone_mode=True)
