"""Dataset folders (manifest.csv + clouds) and the object splits used for tuning and evaluation.

Every threshold and default of the registration and the recogniser was chosen on
:data:`TUNING_OBJECTS` only. The upright merge classifier is trained on the pairs of
:data:`CLASSIFIER_OBJECTS`: the tuning objects and ten more (a classifier trained on ten objects
did not hold its false-positive rate on new ones). The benchmark's 10-object set,
:data:`EVAL10_OBJECTS`, is disjoint from both, so nothing was tuned or trained on it; the
30-object set reports those ten objects separately.
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.core.csv_safety import unguard_record

from .perception.cloud import Cloud
from .perception.errors import CloudError
from .perception.io import read_cloud

log = logging.getLogger(__name__)

#: Rows a manifest may hold (the API's import takes CROWDGRASP_MAX_DATASET_ROWS).
MAX_MANIFEST_ROWS = 100_000
#: Characters of one manifest record: below the csv module's own field limit (131,072), which it
#: would report as a bare csv.Error.
MAX_MANIFEST_RECORD_CHARS = 65_536

TUNING_OBJECTS: tuple[str, ...] = (
    "black_marker", "blue_cup", "fork", "large_clamp", "plastic_apple", "plastic_banana", "shampoo",
    "soap", "stapler_1", "knife",
)
#: Ten objects never used for tuning or training (a seeded draw from the other twenty).
EVAL10_OBJECTS: tuple[str, ...] = (
    "blue_marker", "correction_fluid", "glue_1", "mini_claw_hammer_1", "phillips_screwdriver",
    "plastic_orange", "plastic_peach", "remote_controller_1", "spoon", "suger_2",
)
#: The objects whose rendered views train the upright merge classifier (none of EVAL10_OBJECTS).
CLASSIFIER_OBJECTS: tuple[str, ...] = TUNING_OBJECTS + (
    "flat_screwdriver", "large_marker", "plastic_lemon", "plastic_plum", "poker_1", "red_marker",
    "repellent", "small_clamp", "small_marker", "suger_1",
)


@dataclass
class Entry:
    path: Path
    label: str
    row: dict = field(default_factory=dict)

    @property
    def object_pose(self) -> np.ndarray | None:
        return _matrix(self.row.get("object_pose"), self.path, "object_pose")

    @property
    def camera_pose(self) -> np.ndarray | None:
        return _matrix(self.row.get("camera_pose"), self.path, "camera_pose")

    @property
    def up(self) -> np.ndarray | None:
        """The up direction in the cloud's frame (see :func:`up_from_columns`)."""
        return up_from_columns(self.row.get("up"), self.row.get("camera_pose"), self.path)


def up_from_columns(up: str | None, camera_pose: str | None, where: str | Path) -> np.ndarray | None:
    """The up direction in a cloud's frame from a manifest row: its ``up`` column (3 numbers), else
    its ``camera_pose`` column (cloud frame → a world frame with +z up), else None (unknown).

    Raises :class:`CloudError` naming ``where`` and the column when a value is malformed.
    """
    u = _numbers(up, 3)
    if u is not None:
        if u.size == 0 or np.linalg.norm(u) < 1e-9:
            raise CloudError(f"{where}: the up column must be three numbers, not all zero (got {(up or '').strip()!r})", "bad_up")
        return u / np.linalg.norm(u)
    pose = _matrix(camera_pose, where, "camera_pose")
    return None if pose is None else pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def _numbers(text: str | None, count: int) -> np.ndarray | None:
    """``count`` finite numbers from a whitespace-separated cell; None if the cell is empty, an empty
    array if it does not hold exactly that."""
    if not text or not text.strip():
        return None
    try:
        values = np.array([float(v) for v in text.split()])
    except ValueError:
        return np.zeros(0)
    return values if values.shape == (count,) and np.all(np.isfinite(values)) else np.zeros(0)


def _matrix(text: str | None, path: str | Path, column: str) -> np.ndarray | None:
    m = _numbers(text, 16)
    if m is not None and m.size == 0:
        raise CloudError(f"{path}: the {column} column must be 16 numbers (a row-major 4×4 matrix)", "bad_pose")
    return None if m is None else m.reshape(4, 4)


def manifest_lines(handle: Iterable[str], path: str | Path, max_rows: int = MAX_MANIFEST_ROWS) -> Iterator[str]:
    """The lines of a manifest for ``csv``, refusing (CloudError) more than ``max_rows`` records or a
    record longer than MAX_MANIFEST_RECORD_CHARS, and text that is not UTF-8, as they are read."""
    rows, record, quoted = 0, 0, False
    try:
        for line in handle:
            record += len(line)
            if record > MAX_MANIFEST_RECORD_CHARS:
                raise CloudError(f"{path}: record {rows + 1} is longer than {MAX_MANIFEST_RECORD_CHARS} characters",
                                 "bad_manifest")
            quoted ^= line.count('"') % 2 == 1  # an odd number of quotes opens or closes a quoted field
            if not quoted:
                rows, record = rows + 1, 0
                if rows > max_rows + 1:  # the header is a record too
                    raise CloudError(f"{path}: more than {max_rows} rows; at most {max_rows} are read", "bad_manifest")
            yield line
    except UnicodeDecodeError as exc:
        raise CloudError(f"{path}: not UTF-8 text near byte {exc.start} of a line", "bad_manifest") from exc


def read_manifest(directory: str | Path) -> list[Entry]:
    """Entries of ``directory/manifest.csv`` (header ``cloud,label``; more columns allowed)."""
    d = Path(directory)
    path = d / "manifest.csv"
    if not path.exists():
        raise CloudError(f"{d}: no manifest.csv (dataset folders hold manifest.csv + clouds)", "missing")
    with open(path, newline="", encoding="utf-8-sig") as handle:
        f = manifest_lines(handle, path)
        reader = csv.DictReader(f)
        if not reader.fieldnames or "cloud" not in reader.fieldnames or "label" not in reader.fieldnames:
            raise CloudError(f"{path}: header must have 'cloud' and 'label' columns", "bad_header")
        # cells as they were before a CrowdGrasp export guarded them against spreadsheets
        rows = [unguard_record(r) for r in reader]
        return [Entry(d / r["cloud"], r["label"].strip(), r) for r in rows if r.get("cloud")]


def load_dataset(directory: str | Path, labels: set[str] | None = None) -> tuple[list[tuple[Entry, Cloud]], list[tuple[str, str]]]:
    """Read every cloud of a dataset folder; unreadable ones are returned as ``(path, reason)``."""
    out, bad = [], []
    for e in read_manifest(directory):
        if labels is not None and e.label not in labels:
            continue
        try:
            _ = e.up  # a malformed pose column is this entry's error, reported with its path
            out.append((e, read_cloud(e.path)))
        except CloudError as exc:
            log.warning("%s", exc)
            bad.append((str(e.path), str(exc)))
    return out, bad
