"""Candidate pairwise merges for researchers to judge, and the merge classifiers retrained from them.

A model build records every pair test of Algorithm 1 as a :class:`MergeCandidate` (the views on
each side with their view → node transforms, the registration, the seven metrics, the classifier's
P(success) and decision). Researchers judge candidates; a training job retrains the classifier from
the verdicts (``worker.merge_tasks``), and one trained classifier at a time may be active.

Plain SQLAlchemy and the standard library here, so the web process and the worker share it; the
perception library is imported lazily, and only its NumPy-only parts (``io``, ``cloud``,
``classifier``).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from sqlalchemy import ColumnElement, Select, func, select, update
from sqlalchemy.orm import Session

from backend.core.blobstore import BlobCorrupt, BlobStore
from backend.core.db import utcnow
from backend.models import Grasp, MergeCandidate, MergeClassifierRow, User
from backend.services.errors import ServiceError, conflict

if TYPE_CHECKING:
    from worker.perception.classifier import MergeClassifier
    from worker.perception.cloud import Cloud

log = logging.getLogger(__name__)

#: The seven merge metrics, in the classifier's feature order (worker.perception.metrics.METRIC_NAMES).
METRIC_NAMES: tuple[str, ...] = ("overlap", "d_err", "c_err", "c_avg", "c_dev", "size", "spread")
#: The classifier shipped with the worker for upright registrations (worker.perception.classifier.DEFAULT_PATH).
DEFAULT_CLASSIFIER_PATH = Path(__file__).resolve().parents[2] / "worker" / "merge_classifier.json"
#: Tints of the candidate cloud (``tint=true``): base views blue-ish, registered target views orange-ish.
BASE_TINT = (0.15, 0.45, 1.0)
TARGET_TINT = (1.0, 0.55, 0.1)
TINT_WEIGHT = 0.65  # the rest is the point's own colour, so surface texture still shows
MAX_GRASP_ID = 2_147_483_647

VerdictFilter = Literal["pending", "merge", "reject", "judged"]
CandidateOrder = Literal["uncertain", "newest"]
RegistrationKind = Literal["upright", "free"]


# --- recording candidates (called by the model-build task) ----------------------------------------

def _finite(value: Any) -> float | None:
    """A float, or None for missing/NaN/infinite values (JSON columns refuse NaN on PostgreSQL)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _matrix(value: Any) -> list[list[float]]:
    """A 4×4 homogeneous transform as plain floats; ValueError if it is anything else."""
    rows = [[float(v) for v in row] for row in value]
    if len(rows) != 4 or any(len(r) != 4 for r in rows) or not all(math.isfinite(v) for r in rows for v in r):
        raise ValueError("not a finite 4x4 matrix")
    return rows


def _grasp_view_id(view_id: Any) -> str | None:
    """The view id as a grasp id string, or None when it is no grasp's (e.g. a dataset-folder view)."""
    text = str(view_id).strip()
    if not text.isascii() or not text.isdigit() or not 1 <= int(text) <= MAX_GRASP_ID:
        return None
    return str(int(text))


def registration_kind(method: Any) -> str | None:
    """``"upright"`` or ``"free"`` for a decision's registration method (``Registration.method``:
    ``"upright"``, or e.g. ``"ransac+colored_icp"`` for six degrees of freedom); None if not given."""
    if not method:
        return None
    return "upright" if str(method) == "upright" else "free"


def _views(views: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[list[float]]]] | None:
    ids, transforms = [], []
    for view in views:
        vid = _grasp_view_id(view.get("view_id"))
        if vid is None:
            return None
        ids.append(vid)
        transforms.append(_matrix(view.get("transform")))
    return (ids, transforms) if ids else None


@lru_cache(maxsize=2)
def _read_default(_stamp: tuple[int, int]) -> dict[str, Any]:
    return json.loads(DEFAULT_CLASSIFIER_PATH.read_text())


def default_document() -> dict[str, Any]:
    """The shipped classifier's JSON, read again whenever the file changes (it is retrained in place
    by ``python -m worker.training``). 503 when it cannot be read: the install is broken."""
    try:
        stat = DEFAULT_CLASSIFIER_PATH.stat()
        document = _read_default((stat.st_mtime_ns, stat.st_size))
        float(document["accept_threshold"])
        return document
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.error("the shipped merge classifier %s is unreadable: %s", DEFAULT_CLASSIFIER_PATH, exc)
        raise ServiceError(503, "the shipped merge classifier file is unreadable on this server") from exc


def default_accept_threshold() -> float:
    """The shipped classifier's acceptance threshold on P(success)."""
    return float(default_document()["accept_threshold"])


def record_candidates(db: Session, job_id: int, study_id: int | None, decisions: list[dict],
                      classifier_id: int | None) -> int:
    """Add one :class:`MergeCandidate` per pair decision of a model build to ``db`` (not committed:
    the caller commits it with the models). ``decisions`` are ``build_models(..., keep_decisions=True)``'s
    dicts; those whose views are not grasp records (dataset-folder builds) or that are malformed are
    skipped. ``classifier_id``: the merge classifier row that decided (None: the shipped one); each
    decision carries the threshold it was decided at (one without falls back to that classifier's,
    or the shipped tree's). Returns how many candidates were added."""
    row = db.get(MergeClassifierRow, classifier_id) if classifier_id is not None else None
    if classifier_id is not None and row is None:
        log.warning("job %d: merge classifier %d does not exist; candidates recorded without it", job_id, classifier_id)
        classifier_id = None
    fallback: float | None = row.accept_threshold if row is not None else None
    added = skipped = 0
    for decision in decisions:
        try:
            base = _views(decision.get("base_views") or [])
            target = _views(decision.get("target_views") or [])
            if base is None or target is None:
                skipped += 1
                continue
            metrics = decision.get("metrics") or {}
            threshold = _finite(decision.get("accept_threshold"))
            if threshold is None:
                fallback = default_accept_threshold() if fallback is None else fallback
                threshold = fallback
            candidate = MergeCandidate(
                job_id=job_id, study_id=study_id, label=str(decision.get("label", ""))[:200],
                base_view_ids=base[0], base_transforms=base[1], target_view_ids=target[0], target_transforms=target[1],
                transformation=_matrix(decision["transformation"]),
                registration=registration_kind(decision.get("registration")),
                metrics={name: _finite(metrics.get(name)) for name in METRIC_NAMES},
                p_success=_finite(decision.get("p_success")), accept_threshold=threshold,
                accepted=bool(decision.get("accepted", False)), fitness=_finite(decision.get("fitness")),
                descriptor_gap=_finite(decision.get("descriptor_gap")), classifier_id=classifier_id)
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("job %d: skipping a malformed merge decision (%s)", job_id, exc)
            skipped += 1
            continue
        db.add(candidate)
        added += 1
    log.info("job %d: recorded %d merge candidates (%d decisions not on grasp records or malformed)", job_id,
             added, skipped)
    return added


# --- browsing and judging ---------------------------------------------------------------------------

def candidate_query(verdict: VerdictFilter | None = None, label: str | None = None, job_id: int | None = None,
                    study_id: int | None = None, registration: RegistrationKind | None = None) -> Select:
    """The candidates matching the filters (unordered). ``registration="upright"`` includes the
    candidates recorded before the kind was stored, as :func:`training_rows` counts them."""
    query = select(MergeCandidate)
    if registration == "upright":
        query = query.where((MergeCandidate.registration == "upright") | MergeCandidate.registration.is_(None))
    elif registration == "free":
        query = query.where(MergeCandidate.registration == "free")
    if verdict == "pending":
        query = query.where(MergeCandidate.verdict.is_(None))
    elif verdict == "merge":
        query = query.where(MergeCandidate.verdict.is_(True))
    elif verdict == "reject":
        query = query.where(MergeCandidate.verdict.is_(False))
    elif verdict == "judged":
        query = query.where(MergeCandidate.verdict.is_not(None))
    if label is not None:
        query = query.where(MergeCandidate.label == label)
    if job_id is not None:
        query = query.where(MergeCandidate.job_id == job_id)
    if study_id is not None:
        query = query.where(MergeCandidate.study_id == study_id)
    return query


def list_candidates(db: Session, *, verdict: VerdictFilter | None = None, label: str | None = None,
                    job_id: int | None = None, study_id: int | None = None, registration: RegistrationKind | None = None,
                    order: CandidateOrder = "uncertain", limit: int = 50, offset: int = 0,
                    visible: ColumnElement[bool] | None = None) -> tuple[list[MergeCandidate], int]:
    """A page of candidates and the total matching. ``uncertain``: those whose P(success) is closest
    to the deciding classifier's threshold first (what most needs a human); ``newest``: newest first.
    ``visible`` limits the candidates to those the caller may see (their studies)."""
    query = candidate_query(verdict, label, job_id, study_id, registration)
    if visible is not None:
        query = query.where(visible)
    total = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    if order == "uncertain":
        margin = func.abs(MergeCandidate.p_success - MergeCandidate.accept_threshold)
        query = query.order_by(margin.asc().nulls_last(), MergeCandidate.id.desc())
    else:
        query = query.order_by(MergeCandidate.id.desc())
    return list(db.scalars(query.limit(limit).offset(offset))), total


def set_verdict(candidate: MergeCandidate, user: User, merge: bool) -> MergeCandidate:
    """Record (or change) a researcher's verdict: ``merge`` True means the two sides are one object
    and the registration put them together correctly."""
    candidate.verdict, candidate.judged_by, candidate.judged_at = bool(merge), user.id, utcnow()
    return candidate


def clear_verdict(candidate: MergeCandidate) -> MergeCandidate:
    """Back to pending."""
    candidate.verdict, candidate.judged_by, candidate.judged_at = None, None, None
    return candidate


def judged_count(db: Session, study_id: int | None = None, registration: RegistrationKind | None = None) -> int:
    """How many candidates in scope (one study, or all; of one kind of registration, or both) have a verdict."""
    query = candidate_query("judged", study_id=study_id, registration=registration)
    return db.scalar(select(func.count()).select_from(query.subquery())) or 0


def candidate_ids(db: Session, study_id: int | None = None) -> set[int]:
    """The ids of every candidate in scope (one study, or all), judged or not."""
    query = candidate_query(study_id=study_id).with_only_columns(MergeCandidate.id)
    return set(db.scalars(query))


@dataclass
class TrainingRows:
    """The judged candidates a merge classifier is retrained on, oldest first."""

    ids: list[int] = field(default_factory=list)
    x: list[list[float]] = field(default_factory=list)  # metric rows, METRIC_NAMES order, NaN where missing
    y: list[int] = field(default_factory=list)  # 1 = merge, 0 = reject
    labels: list[str] = field(default_factory=list)  # each candidate's object label
    #: judged candidates in scope left out because another kind of registration decided them
    other_registration: int = 0


def training_rows(db: Session, study_id: int | None = None, registration: RegistrationKind = "upright") -> TrainingRows:
    """Every judged candidate in scope whose pair was registered the ``registration`` way.

    The two kinds of registration give differently distributed metrics, and each has its own
    classifier, so verdicts on one kind never train the other. Candidates recorded before the kind
    was stored (NULL) count as upright, the kind retraining has always been for (:func:`candidate_query`)."""
    rows = TrainingRows()
    query = candidate_query("judged", study_id=study_id, registration=registration).order_by(MergeCandidate.id)
    for c in db.scalars(query):
        metrics = c.metrics or {}
        rows.ids.append(c.id)
        rows.x.append([float("nan") if metrics.get(k) is None else float(metrics[k]) for k in METRIC_NAMES])
        rows.y.append(1 if c.verdict else 0)
        rows.labels.append(c.label)
    rows.other_registration = judged_count(db, study_id) - len(rows.ids)
    return rows


def _view_cloud(db: Session, blobs: BlobStore, candidate_id: int, view_id: str) -> Cloud:
    from worker.perception.errors import CloudError
    from worker.perception.io import read_cloud

    grasp = db.get(Grasp, int(view_id))
    if grasp is None:
        raise conflict(f"merge candidate {candidate_id}: its view grasp {view_id} no longer exists")
    try:
        cloud = read_cloud(blobs.get(grasp.cloud_sha256), name=f"grasp-{grasp.id}.{grasp.cloud_format}")
    except FileNotFoundError as exc:
        raise conflict(f"merge candidate {candidate_id}: the cloud of grasp {view_id} is missing from the blob store") from exc
    except (BlobCorrupt, CloudError, ValueError) as exc:
        raise conflict(f"merge candidate {candidate_id}: the cloud of grasp {view_id} is unreadable ({exc})") from exc
    import numpy as np

    return cloud.select(np.isfinite(cloud.points).all(axis=1))


def candidate_cloud(db: Session, blobs: BlobStore, candidate: MergeCandidate,
                    tint: bool = False) -> tuple[Cloud, int]:
    """The candidate merge put together in the base node's frame: every base view through its view →
    node transform, then every target view through its own and the registration. Returns the cloud
    and how many of its points (the first ones) are the base's. With ``tint``, base points are
    blue-ish and target points orange-ish."""
    import numpy as np

    from worker.perception.cloud import Cloud, concatenate

    parts: list[Cloud] = []
    base_points = 0
    sides = ((candidate.base_view_ids, candidate.base_transforms, None, BASE_TINT),
             (candidate.target_view_ids, candidate.target_transforms, candidate.transformation, TARGET_TINT))
    for view_ids, transforms, registration, colour in sides:
        for view_id, transform in zip(view_ids, transforms):
            cloud = _view_cloud(db, blobs, candidate.id, view_id)
            matrix = np.asarray(transform, dtype=np.float64)
            if registration is not None:
                matrix = np.asarray(registration, dtype=np.float64) @ matrix
            cloud = cloud.transformed(matrix)
            if tint:
                own = cloud.colors if cloud.colors is not None else np.full((len(cloud), 3), 0.5)
                colors = (1 - TINT_WEIGHT) * own + TINT_WEIGHT * np.asarray(colour)
                cloud = Cloud(cloud.points, colors)
            parts.append(cloud)
            if registration is None:
                base_points += len(cloud)
    if not parts:
        raise conflict(f"merge candidate {candidate.id} has no views")
    return concatenate(parts), base_points


# --- merge classifiers ------------------------------------------------------------------------------

def active_classifier_row(db: Session) -> MergeClassifierRow | None:
    """The researcher-activated classifier, or None when the shipped one is in use."""
    return db.scalar(select(MergeClassifierRow).where(MergeClassifierRow.active.is_(True)))


def classifier_document(blobs: BlobStore, row: MergeClassifierRow) -> dict[str, Any]:
    """A stored classifier's JSON (``MergeClassifier.to_dict``); 409 when its blob is gone or damaged."""
    try:
        return json.loads(blobs.get(row.blob_sha256))
    except FileNotFoundError as exc:
        raise conflict(f"merge classifier {row.id}: its file is missing from the blob store") from exc
    except (BlobCorrupt, ValueError, UnicodeDecodeError) as exc:
        raise conflict(f"merge classifier {row.id}: its stored file is unreadable ({exc})") from exc


def tree_rules(model: MergeClassifier) -> list[str]:
    """The tree as one rule per leaf, root to leaf: ``if overlap > 0.41 and d_err <= 0.0032 then merge
    (p=0.93)``; a tree that is a single leaf gives ``always merge|reject (p=…)``."""
    rules: list[str] = []

    def walk(node: int, conditions: list[str]) -> None:
        if model.left[node] < 0:
            p = float(model.p_success[node])
            verdict = "merge" if p >= model.accept_threshold else "reject"
            head = f"if {' and '.join(conditions)} then" if conditions else "always"
            rules.append(f"{head} {verdict} (p={p:.2f})")
            return
        name = model.features[model.feature[node]]
        threshold = f"{float(model.threshold[node]):.5g}"
        walk(model.left[node], [*conditions, f"{name} <= {threshold}"])
        walk(model.right[node], [*conditions, f"{name} > {threshold}"])

    walk(0, [])
    return rules


def classifier_from_document(document: dict[str, Any], what: str) -> MergeClassifier:
    """Parse a classifier document; 409 naming ``what`` when it is not a valid classifier file."""
    from worker.perception.classifier import MergeClassifier
    from worker.perception.errors import ModelError

    try:
        return MergeClassifier.from_dict(document)
    except (ModelError, KeyError, TypeError, ValueError) as exc:
        raise conflict(f"{what}: its stored file is not a valid merge classifier ({exc})") from exc


def load_classifier(blobs: BlobStore, row: MergeClassifierRow) -> MergeClassifier:
    """A stored classifier, ready to apply; 409 when its file is missing or invalid."""
    return classifier_from_document(classifier_document(blobs, row), f"merge classifier {row.id}")


def activate(db: Session, row: MergeClassifierRow | None) -> None:
    """Make ``row`` the active classifier (None: go back to the shipped one). Not committed."""
    db.execute(update(MergeClassifierRow).where(MergeClassifierRow.active.is_(True)).values(active=False))
    db.flush()  # the old one is inactive before the new one is marked: at most one active, always
    if row is not None:
        row.active = True
        db.flush()


def next_version(db: Session) -> int:
    """The version number the next trained classifier gets (1, 2, ...)."""
    return int(db.scalar(select(func.max(MergeClassifierRow.version))) or 0) + 1


def check_activatable(blobs: BlobStore, row: MergeClassifierRow, force: bool) -> None:
    """Refuse (409) to activate a classifier whose file is unusable or, unless ``force``, whose
    cross-validated false-positive rate is over the bound it was trained for."""
    load_classifier(blobs, row)
    fpr, bound = row.cv.get("fpr"), row.cv.get("max_fpr")
    if not force and fpr is not None and bound is not None and float(fpr) > float(bound):
        raise ServiceError(409, f"merge classifier {row.id}: its cross-validated false-positive rate {float(fpr):.3f} "
                                f"is above the bound {float(bound):.3f} it was trained for; pass force=true to "
                                "activate it anyway")


def clean_json(value: Any, max_list: int = 50) -> Any:
    """A JSON-safe copy for responses: NaN/inf become None, long lists (training pairs) are dropped."""
    if isinstance(value, dict):
        return {str(k): clean_json(v, max_list) for k, v in value.items()
                if not (isinstance(v, (list, tuple)) and len(v) > max_list)}
    if isinstance(value, (list, tuple)):
        return [clean_json(v, max_list) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return value
