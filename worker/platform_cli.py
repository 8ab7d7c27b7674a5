"""``crowdgrasp models build`` and ``crowdgrasp recognize``: the worker's jobs run in this process,
against the install's database and blob store (the same code the Celery tasks run)."""

from __future__ import annotations

import hashlib
import json
import sys
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

import click
from tqdm import tqdm

from backend.core.blobstore import UploadStore
from backend.core.config import get_settings
from backend.core.db import session_scope, utcnow
from backend.core.migrate import upgrade
from backend.models import Job, JobKind, JobStatus, ObjectModelRow, Study

if TYPE_CHECKING:  # worker.tasks loads the perception library: only when a command needs it
    from worker.tasks import CollectedViews


@click.group()
def models() -> None:
    """Object models: build them, list them."""


def _dataset_views(directory: Path) -> CollectedViews:
    from worker.datasets import load_dataset
    from worker.perception.builder import ViewItem
    from worker.tasks import CollectedViews

    entries, bad = load_dataset(directory)
    items = [ViewItem(cloud, entry.label, (), str(entry.path.relative_to(directory.resolve())
                                                   if entry.path.is_absolute() else entry.path), up=entry.up)
             for entry, cloud in entries]
    return CollectedViews(items, bad, {entry.label for entry, _ in entries})


@models.command("build")
@click.option("--study", "study_id", type=int, default=None, help="Build from this study's grasp records.")
@click.option("--dataset", "dataset_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Build from a dataset folder instead; its models become the global models.")
@click.option("--mode", type=click.Choice(["incremental", "full"]), default="incremental", show_default=True,
              help="incremental: new views merge into the active models; full: rebuild.")
def models_build(study_id: int | None, dataset_dir: Path | None, mode: str) -> None:
    """Build object models (Algorithm 1), with progress, and make them the active ones."""
    from worker.tasks import JobProgress, run_build

    if study_id is not None and dataset_dir is not None:
        raise click.UsageError("give --study or --dataset, not both")
    settings = get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.sqlalchemy_url)
    url = settings.sqlalchemy_url
    views = None
    if dataset_dir is not None:
        views = _dataset_views(dataset_dir.resolve())
        if not views.items:
            raise click.ClickException(f"{dataset_dir}: no readable clouds")
    params = {"study_id": study_id, "mode": "full" if dataset_dir else mode,
              **({"dataset": str(dataset_dir)} if dataset_dir else {})}
    with session_scope(url) as db:
        if study_id is not None and db.get(Study, study_id) is None:
            raise click.ClickException(f"study {study_id} not found")
        job = Job(kind=JobKind.model_build, params=params, status=JobStatus.running, started_at=utcnow())
        db.add(job)
        db.flush()
        job_id = job.id
    bar = tqdm(total=100, desc="building models", unit="%", file=sys.stderr)

    def echo(fraction: float, message: str) -> None:
        bar.n = round(100 * fraction)
        bar.set_postfix_str(message[:60])
        bar.refresh()

    try:
        result = run_build(job_id, params, settings, JobProgress(None, job_id, url, echo), dataset_views=views)
    except Exception as exc:
        from worker.jobs import fail_job

        fail_job(job_id, url, str(exc))
        raise click.ClickException(f"model build failed: {exc}") from exc
    finally:
        bar.close()
    click.echo(f"built {result['models']} models of {result['objects']} objects from {result['new_views']} views "
               f"in {result['seconds']:.1f} s ({result['merges']} merges, {result['pairs_tested']} registrations tested)")
    for skipped in result["skipped"]:
        click.echo(f"skipped {skipped['view']}: {skipped['reason']}", err=True)


@models.command("list")
@click.option("--study", "study_id", type=int, default=None)
def models_list(study_id: int | None) -> None:
    """The active models: id, label, views, points."""
    settings = get_settings()
    upgrade(settings.sqlalchemy_url)
    with session_scope(settings.sqlalchemy_url) as db:
        rows = db.query(ObjectModelRow).filter(ObjectModelRow.active.is_(True),
                                               ObjectModelRow.study_id.is_(None) if study_id is None
                                               else ObjectModelRow.study_id == study_id).order_by(ObjectModelRow.label)
        for row in rows:
            click.echo(f"{row.id:>6}  {row.label:<30} {len(row.views):>3} views  {row.points:>6} points")


@click.command()
@click.argument("cloud", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--study", "study_id", type=int, default=None, help="Use this study's models (default: the global ones).")
@click.option("--segment", is_flag=True, help="The cloud is a whole tabletop scene: answer per object.")
@click.option("--support-plane", default=None, metavar="HEIGHT | 'A B C D'",
              help="The plane the object rests on, in the cloud's frame: a table height (+z up) or a x + b y + c z + d = 0. "
                   "Grasps are planned clear of it (with --segment the segmented table is used).")
@click.option("--no-planning", is_flag=True, help="The model's grasps as registered, uncorrected.")
@click.option("--json", "as_json", is_flag=True, help="Print the full answer as JSON.")
def recognize(cloud: Path, study_id: int | None, segment: bool, support_plane: str | None, no_planning: bool,
              as_json: bool) -> None:
    """Recognise one cloud (PCD or PLY) against the current models; its grasps planned as the REST API plans them."""
    from worker.tasks import recognize as recognize_task

    settings = get_settings()
    upgrade(settings.sqlalchemy_url)
    # like the API, the query is kept only while it is recognised
    data = cloud.read_bytes()
    uploads, key = UploadStore(settings.upload_root), str(uuid.uuid4())
    uploads.put(key, data)
    try:
        answer = recognize_task(hashlib.sha256(data).hexdigest(), cloud.name,
                                {"study_id": study_id, "segment": segment, "upload": key,
                                 "support_plane": support_plane, "plan": not no_planning})
    finally:
        uploads.delete(key)
    if "error" in answer:
        raise click.ClickException(answer["error"])
    if as_json:
        click.echo(json.dumps(answer, indent=2))
        return
    for item in answer.get("objects", [answer]):
        where = f" at {[round(c, 3) for c in item['centroid']]}" if "centroid" in item else ""
        click.echo(f"{item['label']}{where}  score {item['score']:.3f}  model {item['model_id']}  "
                   f"{len(item['grasps'])} grasps")
        skipped = (item.get("grasp_planning") or {}).get("skipped_corrections")
        if skipped:
            click.echo(f"  not applied (no support plane): {', '.join(skipped)}", err=True)
    click.echo(f"({answer['ms']:.0f} ms)", err=True)
