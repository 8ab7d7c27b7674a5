"""The report: success rates per object and overall, both baselines beside, failures by reason."""

from __future__ import annotations

from typing import Any

import numpy as np

from bench.grasp_eval.config import GraspEvalConfig
from bench.grasp_eval.platform import RECOGNITIONS
from bench.grasp_eval.trials import METHODS, TrialResult


def rate(successes: int, trials: int) -> float | None:
    return successes / trials if trials else None


def report(trials: list[TrialResult], crowd: dict[str, dict[str, Any]], build: dict[str, Any], config: GraspEvalConfig,
           seconds: float, crowd_seconds: float) -> dict[str, Any]:
    """The contract's keys (success_rate, per_object, baselines, trials) and what explains them.

    ``success_rate`` is over every trial of the objects the crowd picked; ``by_rest_pose_coverage``
    splits the same trials by whether the crowd's records hold a view of the rest pose each lay in.
    """
    def successes(method: str, subset: list[TrialResult]) -> int:
        return sum(t.outcomes[method].success for t in subset)

    def summary(subset: list[TrialResult]) -> dict[str, Any]:
        return {"trials": len(subset), "successes": successes("recognised", subset),
                "success_rate": rate(successes("recognised", subset), len(subset)),
                "baselines": {m: rate(successes(m, subset), len(subset)) for m in METHODS[1:]}}

    per_object = {}
    for label in sorted({t.label for t in trials}):
        of_label = [t for t in trials if t.label == label]
        per_object[label] = {"trials": len(of_label), "successes": successes("recognised", of_label),
                             "recognised": sum(t.recognised_as == label for t in of_label),
                             "baselines": {m: successes(m, of_label) for m in METHODS[1:]},
                             "failures": failure_counts(of_label, "recognised"),
                             "trials_in_poses_with_records": sum(t.pose_has_records is True for t in of_label),
                             "successes_in_poses_with_records": successes("recognised", [t for t in of_label if t.pose_has_records])}
    failures = {method: failure_counts(trials, method) for method in METHODS}
    return {
        "grasps_from": RECOGNITIONS,
        "success_rate": rate(successes("recognised", trials), len(trials)),
        "per_object": per_object,
        "baselines": {m: rate(successes(m, trials), len(trials)) for m in METHODS[1:]},
        "trials": len(trials),
        "recognition_accuracy": rate(sum(t.recognised_as == t.label for t in trials), len(trials)),
        "by_rest_pose_coverage": {"poses_with_records": summary([t for t in trials if t.pose_has_records]),
                                  "poses_without_records": summary([t for t in trials if t.pose_has_records is False])},
        "crowd": crowd,
        "objects_not_picked_by_crowd": sorted(label for label, c in crowd.items() if not c["records"]),
        "models": build.get("models"),
        "outcomes_fed_back": sum(t.fed_back for t in trials),
        "failures": failures,
        "settings": {"objects": config.objects, "trials_per_object": config.trials, "seed": config.seed,
                     "crowd_picks": config.crowd_picks, "feedback": config.feedback},
        "seconds": round(seconds, 1),
        "crowd_seconds": round(crowd_seconds, 1),
        "recognition_timing": recognition_timing(trials),
    }


def recognition_timing(trials: list[TrialResult]) -> dict[str, float | None]:
    """Medians over the trials' recognitions (ms): the worker's time with planning, the planning's share,
    the worker's time less it (the recognition without planning), and the HTTP round trip."""
    keys = ("worker_ms", "planning_ms", "without_planning_ms", "round_trip_ms")
    timed = [t.timing for t in trials if t.timing]
    out: dict[str, float | None] = {f"{k[:-3]}_p50_ms": round(float(np.median([t[k] for t in timed])), 1) if timed else None
                                    for k in keys}
    with_, without = out["worker_p50_ms"], out["without_planning_p50_ms"]
    out["planning_ratio_p50"] = round(with_ / without, 3) if with_ and without else None
    return out


def failure_counts(trials: list[TrialResult], method: str) -> dict[str, int]:
    """Why ``method`` failed, over ``trials``: recognition ("recognised as ..."), reach ("no reachable
    grasp", "pre-grasp not reached"), collision ("grasp pose not reached (blocked)"), slip ("dropped",
    "not lifted", "lifted, not between the fingers")."""
    reasons: dict[str, int] = {}
    for trial in trials:
        outcome = trial.outcomes.get(method)
        if outcome is not None and not outcome.success:
            reasons[outcome.reason] = reasons.get(outcome.reason, 0) + 1
    return reasons


def format_table(result: dict[str, Any]) -> list[str]:
    """The success table: per object, then overall, with both baselines beside."""
    lines = [f"{'object':<20} {'trials':>6} {'recognised':>10} {'grasped':>8} {'centroid':>9} {'raw record':>10}"]
    for label, row in result["per_object"].items():
        lines.append(f"{label:<20} {row['trials']:>6} {row['recognised']:>10} {row['successes']:>8} "
                     f"{row['baselines']['centroid_top_down']:>9} {row['baselines']['raw_record']:>10}")

    def pct(value: float | None) -> str:
        return "-" if value is None else f"{100 * value:.0f}%"

    lines.append(f"{'overall':<20} {result['trials']:>6} {pct(result['recognition_accuracy']):>10} "
                 f"{pct(result['success_rate']):>8} {pct(result['baselines']['centroid_top_down']):>9} "
                 f"{pct(result['baselines']['raw_record']):>10}")
    coverage = result["by_rest_pose_coverage"]
    if coverage["poses_without_records"]["trials"]:
        lines.append(f"in rest poses the crowd's records show: {coverage['poses_with_records']['trials']} trials, "
                     f"{pct(coverage['poses_with_records']['success_rate'])}; in poses they do not: "
                     f"{coverage['poses_without_records']['trials']} trials, {pct(coverage['poses_without_records']['success_rate'])}")
    if result["objects_not_picked_by_crowd"]:
        lines.append(f"not picked by the crowd (no model, not in the rate): {', '.join(result['objects_not_picked_by_crowd'])}")
    return lines

