"""Evaluation: graph metrics against a ground truth, prediction accuracy in and out of distribution."""

from cdl.eval.metrics import graph_metrics, score_metrics

__all__ = ["graph_metrics", "score_metrics"]
