from __future__ import annotations

import numpy as np

from worker.bench import heatmap, markdown, metrics_ceiling


def _result(acc: float) -> dict:
    return {"accuracy_mean": acc, "accuracy_std": 0.01, "iterations": [{"accuracy": acc}],
            "confusion": {"labels": ["a", "b"], "predicted": ["a", "b", "unknown"], "matrix": [[9, 0, 1], [1, 9, 0]]},
            "models_per_object": 2.0, "timing": {"build_s": 1.0, "recognize_ms_p50": 50.0, "recognize_ms_p95": 90.0, "queries": 20}}


def test_heatmap_and_markdown(tmp_path):
    res = {"runs": {"sim10": {"graph": _result(0.9), "baseline": _result(0.8), "speedup_p50": 12.0},
                    "sim30": {"graph": _result(0.95), "held_out": {"accuracy_mean": 0.97, "accuracy_std": 0.02, "objects": 10}}},
           "classifier_cv": {"upright": {"n": 100, "accuracy": 0.9, "fpr": 0.02, "tpr": 0.7, "folds": 20, "grouped_by": "object"},
                             "free": {"n": 80, "accuracy": 0.8, "fpr": 0.03, "tpr": 0.4}},
           "classifier_untuned": {"upright": {"pairs": 50, "accuracy": 0.85, "fpr": 0.025, "tpr": 0.5,
                                              "always_reject_accuracy": 0.7,
                                              "ceiling": {"accuracy": 0.87, "fpr": 0.03, "tpr": 0.6}}}}
    heatmap(res["runs"]["sim10"]["graph"], tmp_path / "c.png", "sim10")
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = markdown(res)
    assert "| 10 rendered objects (nothing tuned or trained on) | Algorithm 1 + shortlist (1 it.) | 90.0% ± 1.0% |" in md
    assert "12×" in md and "| CV leaving one of 20 training objects out | upright | 100 | 90.0% | 2.0% | 70.0% |" in md
    assert "| 5-fold CV over pairs, tuning objects | free | 80 | 80.0% | 3.0% | 40.0% |" in md
    assert "| — of which the 10 objects nothing was tuned or trained on | Algorithm 1 + shortlist | 97.0% ± 2.0% |" in md
    assert "| ceiling: random forest, threshold picked on these pairs | upright | 50 | 87.0% | 3.0% | 60.0% |" in md


def test_metrics_ceiling_holds_the_false_positive_bound():
    """The ceiling's threshold keeps false positives within the bound and beats always-reject
    when the metric rows carry signal; on rows without signal it falls back to always-reject."""
    rng = np.random.default_rng(0)
    y = (rng.random(600) < 0.35).astype(int)
    x = rng.normal(size=(600, 7))
    x[:, 1] -= 1.5 * y  # successful merges: a smaller distance error
    c = metrics_ceiling(x[:300], y[:300], x[300:], y[300:], max_fpr=0.03)
    neg = y[300:] == 0
    assert c["fpr"] <= 0.03 and c["accuracy"] > neg.mean() + 0.05 and c["tpr"] > 0.2
    noise = metrics_ceiling(rng.normal(size=(300, 7)), y[:300], rng.normal(size=(300, 7)), y[300:], max_fpr=0.0)
    assert noise["fpr"] == 0.0 and noise["accuracy"] >= neg.mean()


def test_open_set_evaluation_on_real_views(realdata):
    """Strangers (objects without a model) look farther from every model than the known objects do."""
    from worker.datasets import load_dataset
    from worker.evaluate import EvalConfig, evaluate_open_set

    data, _ = load_dataset(realdata / "mosd_dev", {"cookie_tin", "pringles_can", "white_bowl", "teekanne_tea_box"})
    items = [(e.path.name, e.label, c) for e, c in data]
    o = evaluate_open_set(items, EvalConfig(iterations=1, seed=3), strangers_per_object=4, progress=False)
    known = [q for q in o["queries"] if q["known"]]
    strangers = [q for q in o["queries"] if not q["known"]]
    assert len({q["label"] for q in known}) == 2 and len(strangers) == 8
    assert o["descriptor_bar"]["known_queries"] == len(known) == 10
    assert o["no_bar"]["strangers_unknown"] == 0.0 and o["no_bar"]["known_recognised"] >= 0.9
    assert o["descriptor_bar"]["known_recognised"] >= 0.8
    assert min(q["distance"] for q in strangers) > sorted(q["distance"] for q in known)[len(known) // 2]
    md = markdown({"runs": {}, "classifier_cv": {"free": {"n": 1, "accuracy": 1, "fpr": 0, "tpr": 1}},
                   "open_set": {"mosd_dev": {k: v for k, v in o.items() if k != "queries"}}})
    assert "descriptor distance > 0.5 (default)" in md
