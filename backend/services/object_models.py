"""The object models' grasp statistics: what the grasps mapped onto a model add up to, and the
outcomes of executed grasps fed back into them (so the recognition's ranking learns)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from backend.models import ObjectModelRow
from backend.services.errors import ServiceError, not_found


def grasp_stats(grasps: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals over a model's grasps (each with ``attempts`` and ``successes``, as the builder stores them)
    and the index of the best one: highest success rate, then most attempts (the better evidence)."""
    attempts = sum(int(g.get("attempts") or 0) for g in grasps)
    successes = sum(int(g.get("successes") or 0) for g in grasps)
    best_index: int | None = None
    best_key: tuple[float, int] | None = None
    for index, grasp in enumerate(grasps):
        tried = int(grasp.get("attempts") or 0)
        if tried <= 0:
            continue
        key = (int(grasp.get("successes") or 0) / tried, tried)
        if best_key is None or key > best_key:
            best_index, best_key = index, key
    return {"grasps": len(grasps), "attempts": attempts, "successes": successes,
            "success_rate": successes / attempts if attempts else None, "best_index": best_index}


def record_grasp_outcome(db: Session, model_id: int, grasp_id: str, success: bool) -> dict[str, Any]:
    """Count one executed attempt of ``grasp_id`` on model ``model_id`` (and a success if it held).

    The row's ``grasps`` are what recognition ranks by (``worker.tasks`` lays them over the stored
    model's grasps), so a grasp that failed on the robot ranks below the ones that held. Returns the
    updated grasp; a 404 ServiceError names a missing model or a grasp the model does not carry.
    """
    row = db.get(ObjectModelRow, model_id, with_for_update=True)  # concurrent outcomes must not lose counts
    if row is None:
        raise not_found("model", model_id)
    grasps = [dict(g) for g in row.grasps or []]
    index = next((i for i, g in enumerate(grasps) if str(g.get("grasp_id")) == str(grasp_id)), None)
    if index is None:
        known = ", ".join(str(g.get("grasp_id")) for g in grasps[:10]) or "none"
        raise ServiceError(404, f"model {model_id} has no grasp {grasp_id!r} (its grasps: {known})")
    grasp = grasps[index]
    grasp["attempts"] = int(grasp.get("attempts") or 0) + 1
    grasp["successes"] = int(grasp.get("successes") or 0) + (1 if success else 0)
    grasp["success_rate"] = grasp["successes"] / grasp["attempts"]
    row.grasps = grasps  # a new list: the JSON column is not mutation-tracked
    return grasp
