"""Model builds through the platform (``make bench``): grasp records in, models out, via Celery.

    .venv/bin/python -m worker.bench_build [--objects 30] [--views 10] [--concurrency 1,2] [--broker URL]

Imports ``--views`` rendered views of each of ``--objects`` objects as grasp records (a temporary
SQLite database and blob store), then times a full model build — the ``build_models`` plan task,
one ``build_label`` task per object spread over the worker's processes, the ``finish_build`` chord
callback — once per worker concurrency, from the job's creation to its success. Also times the
same build in one process (``crowdgrasp models build``'s path). Uses the Redis broker when it
answers, else the embedded SQLite transport.
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from backend.core.blobstore import BlobStore
from backend.core.config import Settings
from backend.core.db import session_scope, utcnow
from backend.core.migrate import upgrade
from backend.models import Job, JobKind, JobStatus
from backend.services import datasets
from worker.jobs import JobProgress, job_row

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path("/tmp/crowdgrasp-bench/sim30")


def _redis_answers(url: str) -> bool:
    try:
        import redis

        return bool(redis.Redis.from_url(url, socket_connect_timeout=1).ping())
    except Exception:  # noqa: BLE001 - any failure means: use the embedded transport
        return False


def dataset_subset(source: Path, out: Path, objects: int, views: int) -> int:
    """Copy ``views`` views of the first ``objects`` objects of a rendered dataset into ``out``.

    The ``camera_pose`` column goes along, so the imported grasp records know which way is up and
    are built upright, as a robot's are."""
    rows = list(csv.DictReader((source / "manifest.csv").open()))
    labels = sorted({r["label"] for r in rows})[:objects]
    (out / "clouds").mkdir(parents=True, exist_ok=True)
    kept: list[dict[str, str]] = []
    count: dict[str, int] = {}
    for row in rows:
        if row["label"] in labels and count.get(row["label"], 0) < views:
            count[row["label"]] = count.get(row["label"], 0) + 1
            shutil.copy(source / row["cloud"], out / "clouds" / Path(row["cloud"]).name)
            kept.append({"cloud": f"clouds/{Path(row['cloud']).name}", "label": row["label"],
                         "camera_pose": row.get("camera_pose", "")})
    with (out / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["cloud", "label", "camera_pose"])
        writer.writeheader()
        writer.writerows(kept)
    return len(kept)


def compact_build(source: Path, objects: int, views: int, classifier: object = None,
                  free_classifier: object = None, name: str = "") -> dict:
    """One in-process build of ``views`` views of each of the first ``objects`` objects (the records the
    platform bench imports), judged against the renderer's ground truth: models per object, models per
    rest pose its views cover, accepted merges that are wrong, and the candidate rows kept for review."""
    from .datasets import read_manifest
    from .perception.builder import ViewItem, build_models
    from .perception.io import read_cloud
    from .perception.preprocess import DEFAULT_VOXEL, prepare
    from .render import MergeJudge, models_per_rest_pose, truth_from_manifest

    entries = read_manifest(source)
    labels = sorted({e.label for e in entries})[:objects]
    chosen: list = []
    count: dict[str, int] = {}
    for e in entries:
        if e.label in labels and count.get(e.label, 0) < views:
            count[e.label] = count.get(e.label, 0) + 1
            chosen.append(e)
    truth = truth_from_manifest([(e.row["cloud"], e.row) for e in chosen])
    if not truth:
        raise ValueError(f"{source}: the manifest has no rest_pose column (render it with crowdgrasp dataset render)")
    items = [ViewItem(read_cloud(e.path), e.label, view_id=e.row["cloud"], up=e.up) for e in chosen]
    report = build_models(items, classifier, keep_decisions=True, free_classifier=free_classifier)  # type: ignore[arg-type]
    clouds = {i.view_id: prepare(i.cloud, DEFAULT_VOXEL).cloud for i in items}
    judged = MergeJudge(truth, clouds, DEFAULT_VOXEL).judge(report.decisions)
    per_pose = models_per_rest_pose(report.models, truth, {lab: [i.view_id for i in items if i.label == lab]
                                                           for lab in labels})
    from .merge_tasks import MAX_UNJUDGED_PER_LABEL, review_selection
    kept = review_selection(report.decisions)
    # what stays in the database: the selection, then at most MAX_UNJUDGED_PER_LABEL per label
    left = sum(min(sum(d["label"] == lab for d in kept), MAX_UNJUDGED_PER_LABEL) for lab in labels)
    return {"name": name, "objects": len(labels), "views": len(items), "models": len(report.models),
            "models_per_object": len(report.models) / max(len(labels), 1),
            "models_per_rest_pose": float(sum(per_pose.values()) / max(len(per_pose), 1)),
            "models_per_rest_pose_max": max(per_pose.values(), default=0.0),
            "rest_poses": sum(len({truth[i.view_id].rest_pose for i in items if i.label == lab}) for lab in labels),
            "merges": judged["accepted"], "wrong_merges": judged["wrong"], "wrong_merge_rate": judged["wrong_merge_rate"],
            "pair_tests": report.pairs_tested, "candidates_selected": len(kept), "candidate_rows": left,
            "seconds": report.seconds}


def _new_job(url: str) -> int:
    with session_scope(url) as db:
        job = Job(kind=JobKind.model_build, params={"study_id": None, "mode": "full"})
        db.add(job)
        db.flush()
        return job.id


def _wait(url: str, job_id: int, limit_s: float) -> Job:
    deadline = time.time() + limit_s
    while time.time() < deadline:
        with session_scope(url) as db:
            job = job_row(db, job_id)
            if job.status in (JobStatus.succeeded, JobStatus.failed):
                db.expunge(job)
                return job
        time.sleep(0.2)
    raise TimeoutError(f"model build job {job_id} did not finish within {limit_s:.0f} s")


def celery_build(settings: Settings, env: dict[str, str], concurrency: int, limit_s: float) -> dict:
    """One full build by a worker with ``concurrency`` processes; seconds from job creation to success."""
    from backend.core.celery_app import QUEUE_BUILDS, get_celery

    worker_log = settings.data_dir / f"worker-{concurrency}.log"
    with worker_log.open("wb") as sink:
        worker = subprocess.Popen([sys.executable, "-m", "crowdgrasp.cli", "worker", "--concurrency", str(concurrency),
                                   "--loglevel", "WARNING"], cwd=ROOT, env=env, stdout=sink, stderr=sink)
    try:
        celery = get_celery(settings)
        celery.send_task("worker.tasks.ping", queue=QUEUE_BUILDS).get(timeout=60)  # the worker is up
        url = settings.sqlalchemy_url
        job_id = _new_job(url)
        t0 = time.perf_counter()
        celery.send_task("worker.tasks.build_models", args=[job_id], queue=QUEUE_BUILDS)
        job = _wait(url, job_id, limit_s)
        seconds = time.perf_counter() - t0
        if job.status != JobStatus.succeeded or job.result is None:
            raise RuntimeError(f"build failed: {job.error}\n{worker_log.read_text()[-3000:]}")
        return {"concurrency": concurrency, "seconds": seconds, "models": job.result["models"],
                "merges": job.result["merges"], "pairs_tested": job.result["pairs_tested"],
                "task_seconds": job.result["seconds"]}
    finally:
        worker.terminate()
        worker.wait(timeout=30)


def in_process_build(settings: Settings) -> dict:
    from worker.tasks import run_build

    url = settings.sqlalchemy_url
    job_id = _new_job(url)
    with session_scope(url) as db:
        job = job_row(db, job_id)
        job.status, job.started_at = JobStatus.running, utcnow()
    t0 = time.perf_counter()
    result = run_build(job_id, {"study_id": None, "mode": "full"}, settings, JobProgress(None, job_id, url))
    return {"concurrency": "in process", "seconds": time.perf_counter() - t0, "models": result["models"],
            "merges": result["merges"], "pairs_tested": result["pairs_tested"]}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="a rendered dataset (worker.bench renders it)")
    ap.add_argument("--objects", type=int, default=30)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--concurrency", default="1,2", help="worker concurrencies to time, comma-separated")
    ap.add_argument("--broker", default="redis://127.0.0.1:6379/12")
    ap.add_argument("--limit", type=float, default=900, help="seconds a build may take")
    ap.add_argument("--no-compact", dest="compact", action="store_false",
                    help="skip the models-per-rest-pose and wrong-merge table (two more in-process builds)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    manifest = args.data / "manifest.csv"
    if not manifest.exists() or "rest_pose" not in manifest.read_text().split("\n", 1)[0]:
        from .render import list_objects, render_dataset

        # a dataset rendered before the renderer wrote rest poses is rendered again (same seed)
        print(f"rendering {args.objects} objects × 20 views into {args.data} ...", flush=True)
        render_dataset(args.data, list_objects()[:args.objects], 20, seed=1)
    with tempfile.TemporaryDirectory(prefix="crowdgrasp-bench-build-") as tmp:
        home = Path(tmp)
        url = f"sqlite:///{home / 'crowdgrasp.db'}"
        broker = args.broker if _redis_answers(args.broker) else None
        settings = Settings(data_dir=home, database_url=url, broker_url=broker, result_backend=broker,
                            frontend_dist=home / "none")
        env = {**os.environ, "CROWDGRASP_DATA_DIR": str(home), "CROWDGRASP_DATABASE_URL": url}
        env.pop("CROWDGRASP_BROKER_URL", None)
        env.pop("CROWDGRASP_RESULT_BACKEND", None)
        if broker:
            env |= {"CROWDGRASP_BROKER_URL": broker, "CROWDGRASP_RESULT_BACKEND": broker}
        upgrade(url)
        views = dataset_subset(args.data, home / "dataset", args.objects, args.views)
        with session_scope(url) as db:
            report = datasets.import_folder(db, BlobStore(settings.blob_root), home / "dataset", settings)
        print(f"{report.imported} grasp records ({views} views of {args.objects} objects); broker: "
              f"{'Redis' if broker else 'embedded SQLite'}; {os.cpu_count()} CPUs", flush=True)
        compact = compactness(args.data, args.objects, args.views) if args.compact else []
        runs = [in_process_build(settings)]
        print(f"in one process:   {runs[-1]['seconds']:6.1f} s  ({runs[-1]['models']} models, "
              f"{runs[-1]['merges']} merges, {runs[-1]['pairs_tested']} registrations)", flush=True)
        for concurrency in (int(c) for c in args.concurrency.split(",") if c.strip()):
            runs.append(celery_build(settings, env, concurrency, args.limit))
            r = runs[-1]
            print(f"Celery, {concurrency} process{'es' if concurrency > 1 else '  '}: {r['seconds']:6.1f} s  "
                  f"({r['models']} models, {r['merges']} merges, {r['pairs_tested']} registrations; "
                  f"speed-up over one process {runs[0]['seconds'] / r['seconds']:.2f}×)", flush=True)
    return compact + runs


def compactness(data: Path, objects: int, views: int) -> list[dict]:
    """The same views built in one process by the paper's seven-metric tree and by the shipped
    (extended) tree, judged against the renderer's ground truth; prints one line each."""
    from .perception.classifier import load_default, load_extended_default

    print(f"compact, correct models ({objects} objects x {views} views, renderer's ground truth):", flush=True)
    out = []
    for name, classifier in (("seven-metric tree (paper)", load_default()), ("extended tree (strict option)", load_extended_default())):
        r = compact_build(data, objects, views, classifier, name=name)
        out.append(r)
        print(f"  {name:27s} {r['models_per_object']:.2f} models/object, {r['models_per_rest_pose']:.2f} per rest pose "
              f"(worst object {r['models_per_rest_pose_max']:.2f}; {r['rest_poses']} rest poses); "
              f"{r['merges']} merges, {100 * r['wrong_merge_rate']:.1f}% wrong; candidate rows kept "
              f"{r['candidate_rows']} of {r['pair_tests']} pair tests; {r['seconds']:.0f} s", flush=True)
    return out


if __name__ == "__main__":
    main()
