"""Whether a study's records can be evaluated, told before an evaluation job is queued.

The paper's protocol splits each object's records into a training and a test part; an object with one
record has no test view, and an evaluation with no test view has no accuracy (it used to "succeed"
with 0.0% ± 0.0%). The API counts the scope's records per object with one query, as the worker will
see them, and refuses when no object has enough; objects with too few are left out, and said so.
The worker checks again (a record's cloud may turn out unreadable): ``worker.evaluate.eligible``.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.models import CanonicalObject, Grasp
from backend.services.errors import ServiceError

log = logging.getLogger(__name__)

#: Records an object needs: one to train on, one to test. ``worker.evaluate.views_needed`` is 2 for every
#: train fraction (its split keeps one record each side); the backend never imports the worker, so a
#: test holds the two equal.
MIN_RECORDS_PER_OBJECT = 2


def plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def left_out_reason(label: str, records: int, needed: int = MIN_RECORDS_PER_OBJECT) -> str:
    """The same words as the worker's (``worker.evaluate.LeftOut.describe``)."""
    return f"{label} has {plural(records, 'record')}, needs at least {needed}"


@dataclass
class EvaluationScope:
    """A study's labelled records of successful pickups per object (the label models are built under)."""

    study_id: int
    records: Counter[str] = field(default_factory=Counter)
    unlabelled: int = 0
    needed: int = MIN_RECORDS_PER_OBJECT

    @property
    def evaluated(self) -> dict[str, int]:
        return {label: n for label, n in sorted(self.records.items()) if n >= self.needed}

    @property
    def left_out(self) -> list[dict[str, object]]:
        return [{"object": label, "records": n, "needed": self.needed, "reason": left_out_reason(label, n, self.needed)}
                for label, n in sorted(self.records.items()) if n < self.needed]


def evaluation_scope(db: Session, study_id: int) -> EvaluationScope:
    """Count the study's successful records per label in one grouped query. A record's label is its
    canonical object's name when curation mapped it, else its crowd label (``worker.tasks.grasp_label``)."""
    scope = EvaluationScope(study_id)
    rows = db.execute(select(CanonicalObject.name, Grasp.raw_label, func.count())
                      .select_from(Grasp).outerjoin(CanonicalObject, CanonicalObject.id == Grasp.object_id)
                      .where(Grasp.study_id == study_id, Grasp.success.is_(True))
                      .group_by(CanonicalObject.name, Grasp.raw_label))
    for object_name, raw_label, n in rows:
        label = object_name if object_name is not None else (raw_label or "").strip()
        if label:
            scope.records[label] += n
        else:
            scope.unlabelled += n
    return scope


def refusal(scope: EvaluationScope) -> str:
    """Why nothing in the scope can be evaluated, in plain words: which objects, how many, how many needed."""
    why = (f"every object needs at least {plural(scope.needed, 'labelled record')} of a successful pickup "
           "(one to train on, one to test)")
    unlabelled = (f" ({plural(scope.unlabelled, 'successful record')} of the study "
                  f"{'has' if scope.unlabelled == 1 else 'have'} no label yet)") if scope.unlabelled else ""
    if not scope.records:
        return f"study {scope.study_id} has nothing to evaluate: {why}, and it has none{unlabelled}"
    return (f"study {scope.study_id} has nothing to evaluate: {why}, and no object has that many: "
            + "; ".join(str(o["reason"]) for o in scope.left_out) + unlabelled)


def require_evaluable(db: Session, study_id: int) -> EvaluationScope:
    """The study's evaluation scope, or a 409 saying why no object can be evaluated yet."""
    scope = evaluation_scope(db, study_id)
    if not scope.evaluated:
        log.info("evaluation of study %d refused: %s", study_id, refusal(scope))
        raise ServiceError(409, refusal(scope))
    return scope


def queued_message(scope: EvaluationScope) -> str:
    """The queued job's line: what will be evaluated and which objects are left out, and why."""
    line = f"queued: {plural(len(scope.evaluated), 'object')} to evaluate"
    if scope.left_out:
        line += f"; left out {plural(len(scope.left_out), 'object')} with too few records: " + "; ".join(
            str(o["reason"]) for o in scope.left_out)
    return line
