from __future__ import annotations

from worker.bench import heatmap, markdown


def _result(acc: float) -> dict:
    return {"accuracy_mean": acc, "accuracy_std": 0.01, "iterations": [{"accuracy": acc}],
            "confusion": {"labels": ["a", "b"], "predicted": ["a", "b", "unknown"], "matrix": [[9, 0, 1], [1, 9, 0]]},
            "models_per_object": 2.0, "timing": {"build_s": 1.0, "recognize_ms_p50": 50.0, "recognize_ms_p95": 90.0, "queries": 20}}


def test_heatmap_and_markdown(tmp_path):
    res = {"runs": {"sim10": {"graph": _result(0.9), "baseline": _result(0.8), "speedup_p50": 12.0}},
           "classifier_cv": {"n": 100, "accuracy": 0.9, "fpr": 0.02, "tpr": 0.7}}
    heatmap(res["runs"]["sim10"]["graph"], tmp_path / "c.png", "sim10")
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = markdown(res)
    assert "| 10 rendered objects (none tuned on) | Algorithm 1 + shortlist (1 it.) | 90.0% ± 1.0% |" in md
    assert "12×" in md and "| 5-fold CV, tuning objects | 100 | 90.0% | 2.0% | 70.0% |" in md
