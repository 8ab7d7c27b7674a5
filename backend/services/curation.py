"""Label curation: the crowd's free-text labels of a study grouped onto canonical objects.

Each distinct label gets suggestions of where it belongs:
- ``spelling``: the same word but for case, spacing, punctuation or a plural, or a typo (a small edit
  distance), against the canonical objects' names and aliases and against the study's other labels;
- ``clouds``: its records sit in the same built model (Algorithm 1 merged their views) as records of
  another label or object, so the point clouds say they are one object.

Researchers accept or change the suggestions in bulk (:func:`assign_labels`, one transaction, the
object's aliases extended so later uploads map by themselves), and :func:`agreement` says per object
how much the labellers agree.
"""

from __future__ import annotations

import logging
import re
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from backend.models import CanonicalObject, Grasp, ObjectModelRow
from backend.services.errors import ServiceError, conflict

log = logging.getLogger(__name__)

_PUNCTUATION = re.compile(r"[^\w\s]+", re.UNICODE)
_SPACES = re.compile(r"\s+")


@lru_cache(maxsize=8192)  # the same labels and names are compared with each other many times
def normalise(label: str) -> str:
    """Lower case, punctuation and repeated spaces dropped, each word singular (simple English rules):
    ``"Coffee  Mugs!"`` → ``"coffee mug"``."""
    words = _SPACES.sub(" ", _PUNCTUATION.sub(" ", label.lower())).split()
    return " ".join(_singular(w) for w in words)


def _singular(word: str) -> str:
    if len(word) > 4 and word.endswith("ies"):
        return word[:-3] + "y"
    if len(word) > 4 and word.endswith(("ches", "shes", "sses", "xes", "zes")):
        return word[:-2]
    if len(word) > 3 and word.endswith("s") and not word.endswith(("ss", "us", "is")):
        return word[:-1]
    return word


def edit_distance(a: str, b: str, limit: int) -> int:
    """Levenshtein distance with adjacent transpositions counted as one edit; anything over ``limit``
    is reported as ``limit + 1`` (the rows stop early)."""
    if abs(len(a) - len(b)) > limit:
        return limit + 1
    previous2: list[int] = []
    previous = list(range(len(b) + 1))
    for i, ca in enumerate(a, 1):
        current = [i] + [0] * len(b)
        for j, cb in enumerate(b, 1):
            cost = 0 if ca == cb else 1
            current[j] = min(previous[j] + 1, current[j - 1] + 1, previous[j - 1] + cost)
            if i > 1 and j > 1 and ca == b[j - 2] and a[i - 2] == cb:
                current[j] = min(current[j], previous2[j - 2] + 1)
        if min(current) > limit:
            return limit + 1
        previous2, previous = previous, current
    return previous[-1]


@lru_cache(maxsize=8192)
def _letters(text: str) -> dict[str, int]:
    return dict(Counter(text))


def _letter_gap(a: str, b: str) -> int:
    """Letters in one string and not the other, counted with multiplicity: a lower bound on twice the
    edit distance (a substitution changes two, an insertion or deletion one, a swap none)."""
    ca, cb = _letters(a), _letters(b)
    gap = sum(abs(n - cb.get(ch, 0)) for ch, n in ca.items())
    return gap + sum(n for ch, n in cb.items() if ch not in ca)


def typo_limit(text: str) -> int:
    """How many edits still count as a typo: one for short words, two from nine letters on."""
    return 1 if len(text) < 9 else 2


def spelling_detail(label: str, target: str) -> str | None:
    """Why ``label`` reads as ``target``, or None when it does not."""
    if label == target:
        return None
    a, b = normalise(label), normalise(target)
    if not a or not b:
        return None
    if a == b:
        if label.strip().lower() == target.strip().lower():
            return f"{label!r} differs from {target!r} only in case or spacing"
        return f"{label!r} is {target!r} but for case, punctuation or a plural"
    limit = typo_limit(b)
    if abs(len(a) - len(b)) > limit or _letter_gap(a, b) > 2 * limit:
        return None  # cheap bounds first: no edit sequence within the limit can bridge these
    distance = edit_distance(a, b, limit)
    if distance <= limit and min(len(a), len(b)) >= 3:
        return f"{label!r} is {distance} letter{'s' if distance > 1 else ''} away from {target!r} (a typo?)"
    return None


@dataclass
class Suggestion:
    object_id: int | None
    name: str
    reason: str  # "spelling" | "clouds"
    detail: str


@dataclass
class LabelGroup:
    raw_label: str
    records: int
    object_id: int | None
    object_name: str | None
    suggestions: list[Suggestion] = field(default_factory=list)


def _study_records(db: Session, study_id: int) -> list[tuple[int, str, int | None]]:
    rows = db.execute(select(Grasp.id, Grasp.raw_label, Grasp.object_id).where(
        Grasp.study_id == study_id, Grasp.raw_label.is_not(None)).order_by(Grasp.id))
    return [(gid, label.strip(), object_id) for gid, label, object_id in rows if label and label.strip()]


def _models_by_grasp(db: Session, study_id: int, grasp_ids: set[int]) -> dict[int, ObjectModelRow]:
    """The active model each grasp's view sits in (the study's models, then global ones)."""
    found: dict[int, ObjectModelRow] = {}
    models = db.scalars(select(ObjectModelRow).where(
        ObjectModelRow.active.is_(True),
        (ObjectModelRow.study_id == study_id) | ObjectModelRow.study_id.is_(None)).order_by(
        ObjectModelRow.study_id.is_(None), ObjectModelRow.id))
    for model in models:
        for view in model.views or []:
            try:
                gid = int(str(view.get("view_id")))
            except (TypeError, ValueError):
                continue
            if gid in grasp_ids and gid not in found:
                found[gid] = model
    return found


def label_groups(db: Session, study_id: int) -> list[LabelGroup]:
    """The study's distinct labels, most records first, each with its object and suggestions."""
    records = _study_records(db, study_id)
    objects = {o.id: o for o in db.scalars(select(CanonicalObject).where(CanonicalObject.study_id == study_id)
                                           .order_by(CanonicalObject.id))}
    by_label: dict[str, list[tuple[int, int | None]]] = defaultdict(list)
    for gid, label, object_id in records:
        by_label[label].append((gid, object_id))
    label_of = {gid: label for gid, label, _ in records}
    models = _models_by_grasp(db, study_id, set(label_of))

    groups: list[LabelGroup] = []
    for label, rows in sorted(by_label.items(), key=lambda kv: (-len(kv[1]), kv[0].lower(), kv[0])):
        mapped = Counter(object_id for _, object_id in rows if object_id is not None)
        object_id = mapped.most_common(1)[0][0] if mapped else None
        obj = objects.get(object_id) if object_id is not None else None
        group = LabelGroup(label, len(rows), object_id, obj.name if obj else None)
        group.suggestions = _spelling_to_objects(label, object_id, objects)
        group.suggestions += _spelling_to_labels(label, object_id, by_label, group.suggestions)
        group.suggestions += _clouds(label, object_id, [gid for gid, _ in rows], models, label_of, objects)
        groups.append(group)
    return groups


def _spelling_to_objects(label: str, current: int | None, objects: dict[int, CanonicalObject]) -> list[Suggestion]:
    out: list[Suggestion] = []
    for obj in objects.values():
        if obj.id == current:
            continue
        for name in (obj.name, *obj.aliases):
            detail = spelling_detail(label, name)
            if detail is not None or label.lower() == name.lower():
                what = f"the object {obj.name!r}" if name == obj.name else f"{name!r}, an alias of {obj.name!r}"
                out.append(Suggestion(obj.id, obj.name, "spelling", (detail or f"{label!r} is {name!r}") + f": {what}"))
                break
    return out


def _spelling_to_labels(label: str, current: int | None, by_label: dict[str, list[tuple[int, int | None]]],
                        already: list[Suggestion]) -> list[Suggestion]:
    """Other labels of the study that read as this one and are used more (or as often, and sort first):
    the likelier spelling."""
    out: list[Suggestion] = []
    mine = len(by_label[label])
    taken = {s.object_id for s in already}
    for other, rows in by_label.items():
        likelier = len(rows) > mine or (len(rows) == mine and other < label)
        if other == label or not likelier:
            continue
        detail = spelling_detail(label, other)
        if detail is None:
            continue
        mapped = Counter(o for _, o in rows if o is not None)
        object_id = mapped.most_common(1)[0][0] if mapped else None
        if object_id is not None and (object_id == current or object_id in taken):
            continue
        out.append(Suggestion(object_id, other, "spelling", f"{detail}, another label in this study "
                                                            f"({len(rows)} record{'s' if len(rows) != 1 else ''})"))
    return out


def _clouds(label: str, current: int | None, grasp_ids: list[int], models: dict[int, ObjectModelRow],
            label_of: dict[int, str], objects: dict[int, CanonicalObject]) -> list[Suggestion]:
    """Where this label's records sit in a built model that also holds records of other labels."""
    out: list[Suggestion] = []
    per_model = Counter(models[gid].id for gid in grasp_ids if gid in models)
    model_rows = {m.id: m for m in models.values()}
    for model_id, count in per_model.most_common():
        model = model_rows[model_id]
        others = Counter(label_of[gid] for gid, m in models.items() if m.id == model_id and label_of[gid] != label)
        if not others:
            continue
        if model.object_id is not None:
            if model.object_id == current:
                continue
            obj = objects.get(model.object_id)
            target_id, name = model.object_id, obj.name if obj else model.label
        else:
            target_id, name = None, others.most_common(1)[0][0]
        described = ", ".join(f"{n} labelled {other!r}" for other, n in others.most_common(3))
        out.append(Suggestion(target_id, name, "clouds",
                              f"{count} of its records merged into model {model_id} ({model.label!r}) with {described}"))
    return out


def assign_labels(db: Session, study_id: int, raw_labels: list[str], object_id: int | None,
                  new_object_name: str | None) -> tuple[int, CanonicalObject]:
    """Map every record of the study carrying one of ``raw_labels`` onto one object (an existing one,
    or one made here), and add the labels to its aliases; all in the caller's transaction, nothing
    changed on any error. Returns the records updated and the object."""
    if (object_id is None) == (new_object_name is None):
        raise ServiceError(422, "send exactly one of `object_id` or `new_object_name`")
    wanted = list(dict.fromkeys(label.strip() for label in raw_labels if label.strip()))
    if not wanted:
        raise ServiceError(422, "raw_labels: give at least one non-empty label")
    records = _study_records(db, study_id)
    present = {label for _, label, _ in records}
    missing = [label for label in wanted if label not in present]
    if missing:
        raise ServiceError(422, f"raw_labels: {', '.join(repr(m) for m in missing[:5])} label no record in "
                                f"study {study_id}")
    if object_id is not None:
        obj = db.get(CanonicalObject, object_id)
        if obj is None or obj.study_id != study_id:  # another study's object is not there for this one
            raise ServiceError(404, f"object {object_id} is not one of study {study_id}'s objects")
    else:
        name = (new_object_name or "").strip()
        if not name:
            raise ServiceError(422, "new_object_name: must not be blank")
        clash = db.scalar(select(CanonicalObject).where(CanonicalObject.study_id == study_id, CanonicalObject.name == name))
        if clash is not None:
            raise conflict(f"study {study_id} already has an object named {name!r} (object {clash.id}): "
                           "map the labels onto it instead")
        obj = CanonicalObject(study_id=study_id, name=name, description="", aliases=[])
        db.add(obj)
        db.flush()
    chosen = set(wanted)
    ids = [gid for gid, label, _ in records if label in chosen]
    db.execute(update(Grasp).where(Grasp.id.in_(ids)).values(object_id=obj.id).execution_options(
        synchronize_session=False))
    known = {a.lower() for a in obj.aliases} | {obj.name.lower()}
    added: list[str] = []
    for label in wanted:
        if label.lower() not in known:
            known.add(label.lower())
            added.append(label)
    if added:
        obj.aliases = sorted({*obj.aliases, *added})
    db.flush()
    log.info("study %d: %d records of %d labels mapped onto object %d (%d new aliases)", study_id, len(ids),
             len(wanted), obj.id, len(added))
    return len(ids), obj


@dataclass
class Agreement:
    object_id: int
    name: str
    records: int
    labels: list[tuple[str, int]]
    agreement: float | None


def agreement(db: Session, study_id: int) -> list[Agreement]:
    """Per object with records in the study: its records, the labels they carry (most used first) and
    the share of labelled records whose normalised label is the most common one (None: none labelled)."""
    rows = db.execute(select(Grasp.object_id, Grasp.raw_label).where(
        Grasp.study_id == study_id, Grasp.object_id.is_not(None)))
    per_object: dict[int, list[str | None]] = defaultdict(list)
    for object_id, label in rows:
        if object_id is not None:
            per_object[object_id].append(label.strip() if label and label.strip() else None)
    names: dict[int, Any] = dict(db.execute(select(CanonicalObject.id, CanonicalObject.name).where(
        CanonicalObject.id.in_(list(per_object)))).all()) if per_object else {}
    out: list[Agreement] = []
    for object_id, labels in per_object.items():
        written = [label for label in labels if label is not None]
        counts = Counter(written).most_common()
        normalised = Counter(normalise(label) for label in written)
        share = normalised.most_common(1)[0][1] / len(written) if written else None
        out.append(Agreement(object_id, names.get(object_id, f"object {object_id}"), len(labels),
                             sorted(counts, key=lambda kv: (-kv[1], kv[0])), share))
    return sorted(out, key=lambda a: (-a.records, a.name))
