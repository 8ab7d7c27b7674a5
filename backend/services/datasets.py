"""The dataset folder (DESIGN.md): ``manifest.csv`` with ``cloud,label`` (and more columns) + cloud files.

Export writes a study's labelled grasps in that format; import reads one into grasp records. Import is
all or nothing: every row is checked first, and one bad row imports nothing, with every problem named.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path, PurePosixPath

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.core.blobstore import BlobCorrupt, BlobStore, atomic_write
from backend.core.config import Settings
from backend.core.csv_safety import guard_record, unguard_record
from backend.core.db import utcnow
from backend.core.units import in_words
from backend.models import CanonicalObject, Grasp, Study
from backend.services.errors import ServiceError
from backend.services.grasps import validate_cloud
from backend.services.objects import object_for_label
from worker.datasets import manifest_lines, up_from_columns
from worker.perception.errors import CloudError
from worker.perception.io import pcd_bytes, read_cloud

log = logging.getLogger(__name__)

MANIFEST = "manifest.csv"
EXPORT_COLUMNS = ["cloud", "label", "raw_label", "object", "session", "grasp_id", "captured_at", "success",
                  "grasp_pose", "up", "sha256"]
#: A robot's grasp-record cloud is in its base frame, whose +z points up.
BASE_FRAME_UP = (0.0, 0.0, 1.0)


def grasp_up(grasp: Grasp) -> np.ndarray | None:
    """Which way is up in a grasp record's cloud: +z for a robot's (its base frame); for an imported
    one, what its manifest's ``up`` or ``camera_pose`` column said (None if neither, or malformed:
    dataset clouds may be in any frame)."""
    if grasp.source != "import":
        return np.array(BASE_FRAME_UP)
    manifest = (grasp.extra or {}).get("manifest") or {}
    try:
        return up_from_columns(manifest.get("up"), manifest.get("camera_pose"), f"grasp {grasp.id}")
    except CloudError as exc:
        log.warning("%s; its up direction is treated as unknown", exc)
        return None


def export_label(grasp: Grasp, objects: dict[int, str]) -> str | None:
    """A dataset's label is the canonical object when the crowd label was mapped onto one."""
    if grasp.object_id is not None and grasp.object_id in objects:
        return objects[grasp.object_id]
    return grasp.raw_label.strip() if grasp.raw_label and grasp.raw_label.strip() else None


def iter_export(db: Session, blobs: BlobStore, study_id: int) -> Iterator[tuple[dict[str, str], bytes]]:
    """(manifest row, PCD bytes) for every labelled, successful grasp of the study."""
    if db.get(Study, study_id) is None:
        raise ServiceError(404, f"study {study_id} not found")
    objects = dict(db.execute(select(CanonicalObject.id, CanonicalObject.name).where(
        CanonicalObject.study_id == study_id)).all())
    grasps = db.scalars(select(Grasp).where(Grasp.study_id == study_id, Grasp.success.is_(True)).order_by(Grasp.id))
    for grasp in grasps:
        label = export_label(grasp, objects)
        if label is None:
            continue
        try:
            data = blobs.get(grasp.cloud_sha256)
        except (FileNotFoundError, BlobCorrupt) as exc:
            raise ServiceError(410, f"grasp {grasp.id}: its cloud file is missing or corrupt in the blob store") from exc
        if grasp.cloud_format != "pcd":
            data = pcd_bytes(read_cloud(data, fmt=grasp.cloud_format))
        row = {
            "cloud": f"clouds/grasp-{grasp.id}.pcd", "label": label, "raw_label": grasp.raw_label or "",
            "object": objects.get(grasp.object_id, "") if grasp.object_id else "",
            "session": str(grasp.session_id or ""), "grasp_id": str(grasp.id),
            "captured_at": grasp.captured_at.isoformat(), "success": "true",
            "grasp_pose": json.dumps(grasp.gripper_pose) if grasp.gripper_pose else "",
            "up": " ".join(f"{v:.6g}" for v in up) if (up := grasp_up(grasp)) is not None else "",
            "sha256": grasp.cloud_sha256 if grasp.cloud_format == "pcd" else "",
        }
        yield row, data


def _manifest_text(rows: list[dict[str, str]]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=EXPORT_COLUMNS)
    writer.writeheader()
    writer.writerows(guard_record(row) for row in rows)  # crowd labels: no cell may run as a formula
    return out.getvalue()


def export_to_folder(db: Session, blobs: BlobStore, study_id: int, directory: Path) -> int:
    """Write the dataset folder; the manifest is written last and atomically, so a crash leaves no
    manifest naming missing files. Returns the number of clouds written."""
    (directory / "clouds").mkdir(parents=True, exist_ok=True)
    rows = []
    for row, data in iter_export(db, blobs, study_id):
        atomic_write(directory / row["cloud"], data)
        rows.append(row)
    atomic_write(directory / MANIFEST, _manifest_text(rows).encode())
    return len(rows)


def export_zip(db: Session, blobs: BlobStore, study_id: int) -> bytes:
    buffer = io.BytesIO()
    rows = []
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for row, data in iter_export(db, blobs, study_id):
            archive.writestr(row["cloud"], data)
            rows.append(row)
        archive.writestr(MANIFEST, _manifest_text(rows))
    return buffer.getvalue()


@dataclass
class ImportReport:
    imported: int = 0
    already_present: int = 0
    problems: list[str] = field(default_factory=list)


@dataclass
class _Row:
    line: int
    data: bytes
    label: str
    fmt: str
    points: int
    has_color: bool
    captured_at: datetime
    gripper_pose: dict | None
    extra: dict


def read_manifest(directory: Path, max_rows: int = 100_000) -> list[dict[str, str]]:
    """The manifest's rows, each cell as it was before export guarded it against spreadsheets
    (``backend.core.csv_safety``), so an exported dataset imports with the same labels."""
    manifest = directory / MANIFEST
    if not manifest.is_file():
        raise ServiceError(422, f"{manifest}: no manifest.csv in the dataset folder")
    with manifest.open(newline="", encoding="utf-8-sig") as raw:
        handle = manifest_lines(raw, manifest, max_rows)  # bounded as it is read
        reader = csv.DictReader(handle)
        if reader.fieldnames is None or not {"cloud", "label"} <= set(reader.fieldnames):
            raise ServiceError(422, f"{manifest}: the header must include the columns cloud,label")
        return [unguard_record(record) for record in reader]


def import_folder(db: Session, blobs: BlobStore, directory: Path, settings: Settings,
                  study_id: int | None = None) -> ImportReport:
    """Check every row, then store all clouds and rows in one transaction (or nothing)."""
    if study_id is not None and db.get(Study, study_id) is None:
        raise ServiceError(404, f"study {study_id} not found")
    report = ImportReport()
    rows: list[_Row] = []
    root = directory.resolve()
    try:
        records = read_manifest(directory, settings.max_dataset_rows)
    except CloudError as exc:
        raise ServiceError(422, str(exc)) from exc
    for line, record in enumerate(records, start=2):
        where = f"{MANIFEST} line {line}"
        cloud_name, label = (record.get("cloud") or "").strip(), (record.get("label") or "").strip()
        if not cloud_name or not label:
            report.problems.append(f"{where}: cloud and label must both be given")
            continue
        path = (root / PurePosixPath(cloud_name)).resolve()
        if root not in path.parents:
            report.problems.append(f"{where}: {cloud_name} lies outside the dataset folder")
            continue
        if not path.is_file():
            report.problems.append(f"{where}: {cloud_name} does not exist")
            continue
        size = path.stat().st_size
        if size > settings.max_upload_bytes:  # the same bound as an upload, checked before reading
            report.problems.append(f"{where}: {cloud_name} is {in_words(size)}; clouds of at most "
                                   f"{in_words(settings.max_upload_bytes)} are imported")
            continue
        data = path.read_bytes()
        try:
            fmt, cloud = validate_cloud(data, path.name, settings)
        except CloudError as exc:
            report.problems.append(f"{where}: {cloud_name}: {exc}")
            continue
        try:
            captured = datetime.fromisoformat(record["captured_at"]) if record.get("captured_at") else utcnow()
            if captured.tzinfo is None:
                raise ValueError("captured_at needs a timezone")
            pose = json.loads(record["grasp_pose"]) if record.get("grasp_pose") else None
        except (ValueError, TypeError) as exc:
            report.problems.append(f"{where}: {exc}")
            continue
        extra = {k: v for k, v in record.items() if k not in ("cloud", "label", "captured_at", "grasp_pose") and k}
        rows.append(_Row(line, data, label, fmt, len(cloud), cloud.colors is not None, captured, pose, extra))
    if report.problems:
        return report
    for row in rows:
        digest = blobs.put(row.data)
        exists = db.scalar(select(Grasp.id).where(Grasp.source == "import", Grasp.cloud_sha256 == digest,
                                                  Grasp.raw_label == row.label))
        if exists is not None:
            report.already_present += 1
            continue
        db.add(Grasp(source="import", study_id=study_id, captured_at=row.captured_at, raw_label=row.label,
                     object_id=object_for_label(db, study_id, row.label), cloud_sha256=digest, cloud_format=row.fmt,
                     cloud_points=row.points, cloud_has_color=row.has_color, gripper_pose=row.gripper_pose,
                     finger_forces=None, success=True, extra={"manifest": row.extra, "source_dir": str(directory)}))
        report.imported += 1
    db.flush()
    log.info("imported %d clouds from %s (%d already present)", report.imported, directory, report.already_present)
    return report
