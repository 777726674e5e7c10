"""Evaluation: graph metrics against a ground truth, prediction in and out of distribution."""

from cdl.eval.metrics import graph_metrics, score_metrics

__all__ = ["graph_metrics", "score_metrics"]
