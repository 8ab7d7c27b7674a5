"""Candidate merges without unbounded growth: which pair tests are kept for review, and the per-label cap."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import func, select

from backend.core.db import session_scope
from backend.core.migrate import upgrade
from backend.models import MergeCandidate
from backend.services.merges import record_candidates
from worker.merge_tasks import SAMPLE_FRACTION, UNCERTAIN_BAND, prune_candidates, review_selection

EYE = np.eye(4).tolist()
METRICS = {"overlap": 0.5, "d_err": 0.004, "c_err": 0.1, "c_avg": 0.05, "c_dev": 0.02, "size": 100.0, "spread": 0.01}


def _decision(k: int, p: float, label: str = "mug", threshold: float = 0.7, merged: bool | None = None) -> dict:
    d = {"label": label, "base": f"{label}-{k}a", "target": f"{label}-{k}b",
         "base_views": [{"view_id": str(1000 + 2 * k), "transform": EYE}],
         "target_views": [{"view_id": str(1001 + 2 * k), "transform": EYE}],
         "transformation": EYE, "registration": "upright", "metrics": METRICS, "p_success": p,
         "accepted": p >= threshold, "accept_threshold": threshold, "fitness": 0.5, "descriptor_gap": 0.1}
    if merged is not None:
        d["merged"] = merged
    return d


def test_review_keeps_merges_uncertain_ones_and_a_stable_sample() -> None:
    rng = np.random.default_rng(0)
    clear_rejects = [_decision(k, float(rng.uniform(0.0, 0.7 - UNCERTAIN_BAND - 0.01))) for k in range(2000)]
    uncertain = [_decision(3000 + k, 0.7 - UNCERTAIN_BAND / 2) for k in range(30)]
    merged = [_decision(4000 + k, 0.99, merged=True) for k in range(9)]
    accepted_unmerged = [_decision(5000 + k, 0.99, merged=False) for k in range(5)]
    decisions = clear_rejects + uncertain + merged + accepted_unmerged
    kept = review_selection(decisions)
    ids = {d["base"] for d in kept}
    assert all(d["base"] in ids for d in merged + uncertain)
    assert not any(d["base"] in ids for d in accepted_unmerged)  # certain and not made into a merge
    sampled = sum(d["base"] in ids for d in clear_rejects)
    # a 5% audit sample of the clear decisions (binomial: 100 ± 3 sigma of ~10)
    assert abs(sampled - SAMPLE_FRACTION * len(clear_rejects)) < 35
    # the draw depends on the pair's views only: the same build keeps the same rows, in build order
    assert review_selection(list(decisions)) == kept
    assert [decisions.index(d) for d in kept] == sorted(decisions.index(d) for d in kept)
    # without the merged key (older decisions) every accepted one is a merge
    legacy = {k: v for k, v in merged[0].items() if k != "merged"}
    assert review_selection([legacy], sample_fraction=0.0) == [legacy]


def test_review_treats_missing_probabilities_as_certain() -> None:
    d = _decision(1, 0.5)
    d["p_success"] = None
    assert review_selection([d], sample_fraction=0.0) == []


@pytest.fixture()
def db_url(tmp_path) -> str:
    url = f"sqlite:///{tmp_path / 'prune.db'}"
    upgrade(url)
    return url


def _count(db, label: str, judged: bool | None = None) -> int:
    q = select(func.count()).select_from(MergeCandidate).where(MergeCandidate.label == label)
    if judged is not None:
        q = q.where(MergeCandidate.verdict.is_not(None) if judged else MergeCandidate.verdict.is_(None))
    return int(db.scalar(q))


def test_prune_caps_each_labels_unjudged_backlog(db_url: str) -> None:
    with session_scope(db_url) as db:
        # three builds' worth of candidates for "mug", one small build for "cup"
        for build in range(3):
            record_candidates(db, None, None, [_decision(100 * build + k, p)
                                               for k, p in enumerate(np.linspace(0.0, 1.0, 40))], None)
        record_candidates(db, None, None, [_decision(900 + k, 0.1, label="cup") for k in range(5)], None)
        db.flush()
        judged = db.scalars(select(MergeCandidate).where(MergeCandidate.label == "mug").limit(7)).all()
        for c in judged:
            c.verdict = False
    with session_scope(db_url) as db:
        pruned = prune_candidates(db, {"mug", "cup"}, max_unjudged=20)
    with session_scope(db_url) as db:
        assert pruned == 120 - 7 - 20
        assert _count(db, "mug", judged=False) == 20 and _count(db, "mug", judged=True) == 7  # verdicts stay
        assert _count(db, "cup") == 5  # under the cap: untouched
        kept = db.scalars(select(MergeCandidate).where(MergeCandidate.label == "mug",
                                                       MergeCandidate.verdict.is_(None))).all()
        # accepted ones first, then the least certain
        assert all(c.accepted for c in kept)
        assert max(abs(c.p_success - c.accept_threshold) for c in kept) <= 0.31
    with session_scope(db_url) as db:  # a second prune finds nothing over the cap
        assert prune_candidates(db, None, max_unjudged=20) == 0
