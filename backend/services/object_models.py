"""Read-side figures of the object models: what the grasps mapped onto a model add up to."""

from __future__ import annotations

from typing import Any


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
