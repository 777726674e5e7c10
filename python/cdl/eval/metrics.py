"""Graph metrics of a learned causal graph against the ground truth (paper App. D.2.1).

Graphs are ``(d, d + 1)`` (row = effect, column = cause, last column = action). The diagonal
``s_i(t) -> s_i(t+1)`` is present for every variable by Assumption A3 and every method forces it
on, so it carries no information: all metrics here are computed over the ``d * d`` off-diagonal
entries (cross edges and action edges) only, the same way for every method. Pass
``include_diagonal=True`` to score all ``d * (d + 1)`` entries instead.

``score_metrics`` also follows the paper's protocol for score matrices (CMI for CDL, edge
probabilities for Reg): ROC AUC over the entries, and the threshold picked by a linear search over
the observed scores for the best F1.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from sklearn.metrics import roc_auc_score

__all__ = ["graph_metrics", "off_diagonal_mask", "score_metrics"]


def off_diagonal_mask(d: int) -> npt.NDArray[np.bool_]:
    """Boolean ``(d, d + 1)`` mask that is False exactly on the diagonal ``[i, i]``."""
    mask = np.ones((d, d + 1), dtype=bool)
    mask[np.arange(d), np.arange(d)] = False
    return mask


def _check_pair(name: str, a: npt.ArrayLike, truth: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    a, t = np.asarray(a), np.asarray(truth)
    if t.ndim != 2 or t.shape[1] != t.shape[0] + 1:
        raise ValueError(f"truth must have shape (d, d + 1), got shape {t.shape}")
    if a.shape != t.shape:
        raise ValueError(f"{name} has shape {a.shape} but truth has shape {t.shape}")
    if t.dtype != np.bool_:
        raise TypeError(f"truth must be a boolean matrix, got dtype {t.dtype}")
    return a, t


def _entries(d: int, include_diagonal: bool) -> npt.NDArray[np.bool_]:
    return np.ones((d, d + 1), dtype=bool) if include_diagonal else off_diagonal_mask(d)


def _confusion(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    tp = int(np.sum(pred & truth))
    fp = int(np.sum(pred & ~truth))
    fn = int(np.sum(~pred & truth))
    tn = int(np.sum(~pred & ~truth))
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {
        "accuracy": (tp + tn) / max(1, tp + fp + fn + tn),
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
    }


def graph_metrics(
    pred: npt.ArrayLike, truth: npt.ArrayLike, *, include_diagonal: bool = False
) -> dict[str, float]:
    """Accuracy, precision, recall and F1 (plus confusion counts) of a boolean graph.

    Precision is 1 when nothing is predicted and recall is 1 when nothing is true (no wrong
    claims, nothing missed); F1 is 0 when both precision and recall are 0.
    """
    p, t = _check_pair("pred", pred, truth)
    if p.dtype != np.bool_:
        raise TypeError(f"pred must be a boolean matrix, got dtype {p.dtype}; use score_metrics")
    mask = _entries(t.shape[0], include_diagonal)
    return _confusion(p[mask], t[mask])


def score_metrics(
    scores: npt.ArrayLike,
    truth: npt.ArrayLike,
    threshold: float,
    *,
    include_diagonal: bool = False,
) -> dict[str, float]:
    """Metrics of a score matrix: at ``threshold``, ROC AUC, and at the best-F1 threshold.

    An edge is ``score >= threshold``. The best-F1 search tries every distinct observed score as
    the threshold (a linear search over all graphs the scores can give) and keeps the lowest one
    among those with the highest F1. Keys: ``accuracy, precision, recall, f1`` (at ``threshold``),
    ``roc_auc`` (NaN when the truth has only one class), ``best_threshold``, ``best_accuracy``,
    ``best_precision``, ``best_recall``, ``best_f1``.
    """
    s, t = _check_pair("scores", scores, truth)
    s = s.astype(np.float64)
    if np.isnan(s).any():
        raise ValueError(f"scores of shape {s.shape} contain NaN")
    if np.isnan(threshold):
        raise ValueError("threshold must be a number, got NaN")
    mask = _entries(t.shape[0], include_diagonal)
    sv, tv = s[mask], t[mask]
    out = _confusion(sv >= threshold, tv)
    out["threshold"] = float(threshold)
    out["roc_auc"] = float(roc_auc_score(tv, sv)) if 0 < tv.sum() < tv.size else float("nan")
    best_f1, best_t, best = -1.0, float(threshold), out
    for candidate in np.unique(sv):
        m = _confusion(sv >= candidate, tv)
        if m["f1"] > best_f1:
            best_f1, best_t, best = m["f1"], float(candidate), m
    out["best_threshold"] = best_t
    for key in ("accuracy", "precision", "recall", "f1"):
        out[f"best_{key}"] = best[key]
    return out
