"""Evaluation: graph metrics against a ground truth, prediction in and out of distribution.

* :mod:`cdl.eval.metrics` -- :func:`graph_metrics`, :func:`score_metrics` (App. D.2.1);
* :mod:`cdl.eval.prediction` -- k-step ID / OOD prediction (App. D.2.2);
* :mod:`cdl.eval.runs` -- :func:`evaluate` of a training run directory (``cdl eval``);
* :mod:`cdl.eval.oracle` -- :func:`cmi_upper_bound`, an upper bound on an environment's true
  CMI per edge (which edges any estimator can find at a threshold).

``evaluate``, ``evaluate_prediction`` and ``cmi_upper_bound`` are imported on first use (they
need torch).
"""

from typing import Any

from cdl.eval.metrics import graph_metrics, score_metrics

__all__ = ["cmi_upper_bound", "evaluate", "evaluate_prediction", "graph_metrics", "score_metrics"]


def __getattr__(name: str) -> Any:
    if name == "evaluate":
        from cdl.eval.runs import evaluate

        return evaluate
    if name == "evaluate_prediction":
        from cdl.eval.prediction import evaluate_prediction

        return evaluate_prediction
    if name == "cmi_upper_bound":
        from cdl.eval.oracle import cmi_upper_bound

        return cmi_upper_bound
    raise AttributeError(f"module 'cdl.eval' has no attribute {name!r}")
