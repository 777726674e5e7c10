"""Graph metrics against hand-computed cases and scikit-learn; prediction evaluation; figures."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import accuracy_score, f1_score, precision_score, recall_score, roc_auc_score

from cdl.eval.metrics import graph_metrics, off_diagonal_mask, score_metrics

# ---------------------------------------------------------------------------------------------
# Graph metrics


def _truth_3() -> np.ndarray:
    """d = 3: s0 -> s1, s1 -> s2, action -> s0 and s1 (plus the diagonal)."""
    t = np.zeros((3, 4), dtype=bool)
    t[np.arange(3), np.arange(3)] = True
    t[1, 0] = t[2, 1] = True
    t[0, 3] = t[1, 3] = True
    return t


def test_off_diagonal_mask_counts() -> None:
    m = off_diagonal_mask(4)
    assert m.shape == (4, 5)
    assert m.sum() == 4 * 4
    assert not m[np.arange(4), np.arange(4)].any()
    assert m[:, 4].all()


def test_graph_metrics_hand_computed() -> None:
    truth = _truth_3()
    pred = truth.copy()
    pred[2, 1] = False  # one false negative
    pred[0, 2] = True  # one false positive
    pred[2, 2] = False  # the diagonal is ignored
    m = graph_metrics(pred, truth)
    # 9 off-diagonal entries: 4 true edges (tp 3, fn 1), 5 non-edges (fp 1, tn 4).
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (3, 1, 1, 4)
    assert m["accuracy"] == pytest.approx(7 / 9)
    assert m["precision"] == pytest.approx(3 / 4)
    assert m["recall"] == pytest.approx(3 / 4)
    assert m["f1"] == pytest.approx(3 / 4)
    full = graph_metrics(pred, truth, include_diagonal=True)
    assert (full["tp"], full["fn"]) == (5, 2)
    assert full["accuracy"] == pytest.approx(9 / 12)


def test_graph_metrics_perfect_and_empty() -> None:
    truth = _truth_3()
    assert graph_metrics(truth, truth)["f1"] == 1.0
    assert graph_metrics(truth, truth)["accuracy"] == 1.0
    empty = np.zeros_like(truth)
    m = graph_metrics(empty, truth)
    assert m["precision"] == 1.0 and m["recall"] == 0.0 and m["f1"] == 0.0
    diag_only = np.eye(3, 4, dtype=bool)
    m = graph_metrics(diag_only, diag_only)
    assert m["recall"] == 1.0 and m["accuracy"] == 1.0


def test_graph_metrics_match_sklearn() -> None:
    rng = np.random.default_rng(0)
    for d in (2, 5, 9):
        for _ in range(5):
            truth = rng.random((d, d + 1)) < 0.3
            pred = rng.random((d, d + 1)) < 0.4
            mask = off_diagonal_mask(d)
            m = graph_metrics(pred, truth)
            yt, yp = truth[mask], pred[mask]
            assert m["accuracy"] == pytest.approx(accuracy_score(yt, yp))
            assert m["precision"] == pytest.approx(precision_score(yt, yp, zero_division=1.0))
            assert m["recall"] == pytest.approx(recall_score(yt, yp, zero_division=1.0))
            assert m["f1"] == pytest.approx(f1_score(yt, yp, zero_division=0.0))


def test_score_metrics_roc_auc_and_best_threshold() -> None:
    rng = np.random.default_rng(1)
    d = 6
    truth = rng.random((d, d + 1)) < 0.3
    truth[0, 1] = True
    truth[0, 2] = False
    scores = rng.random((d, d + 1))
    mask = off_diagonal_mask(d)
    m = score_metrics(scores, truth, 0.5)
    assert m["roc_auc"] == pytest.approx(roc_auc_score(truth[mask], scores[mask]))
    at_half = graph_metrics(scores >= 0.5, truth)
    for key in ("accuracy", "precision", "recall", "f1"):
        assert m[key] == pytest.approx(at_half[key])
    # Brute force over every threshold the scores allow.
    best = max(graph_metrics(scores >= t, truth)["f1"] for t in np.unique(scores[mask]))
    assert m["best_f1"] == pytest.approx(best)
    assert m["best_f1"] >= m["f1"]
    again = graph_metrics(scores >= m["best_threshold"], truth)
    assert again["f1"] == pytest.approx(m["best_f1"])
    assert again["accuracy"] == pytest.approx(m["best_accuracy"])


def test_score_metrics_separable_scores_are_perfect() -> None:
    truth = _truth_3()
    scores = np.where(truth, 0.3, 0.01)
    scores[0, 1] = 0.02  # a non-edge just above the other non-edges
    m = score_metrics(scores, truth, threshold=0.5)
    assert m["roc_auc"] == 1.0
    assert m["best_f1"] == 1.0 and m["best_accuracy"] == 1.0
    assert m["best_threshold"] == pytest.approx(0.3)
    assert m["recall"] == 0.0  # nothing reaches 0.5


def test_score_metrics_one_class_auc_is_nan() -> None:
    truth = np.eye(3, 4, dtype=bool)
    m = score_metrics(np.random.default_rng(0).random((3, 4)), truth, 0.5)
    assert np.isnan(m["roc_auc"])


@pytest.mark.parametrize(
    ("pred", "truth", "error", "match"),
    [
        (np.zeros((3, 4), bool), np.zeros((3, 3), bool), ValueError, "truth must have shape"),
        (np.zeros((2, 3), bool), np.zeros((3, 4), bool), ValueError, "pred has shape"),
        (np.zeros((3, 4)), np.zeros((3, 4), bool), TypeError, "pred must be a boolean"),
        (np.zeros((3, 4), bool), np.zeros((3, 4)), TypeError, "truth must be a boolean"),
    ],
)
def test_graph_metrics_bad_input(pred, truth, error, match) -> None:
    with pytest.raises(error, match=match):
        graph_metrics(pred, truth)


def test_score_metrics_nan_rejected() -> None:
    s = np.zeros((3, 4))
    s[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        score_metrics(s, _truth_3(), 0.5)


# ---------------------------------------------------------------------------------------------
# Figures


def _red_boxes(ax) -> list[tuple[float, float]]:
    from matplotlib.patches import Rectangle

    return sorted(
        (p.get_x() + 0.5, p.get_y() + 0.5)
        for p in ax.patches
        if isinstance(p, Rectangle) and p.get_edgecolor()[:3] == (1.0, 0.0, 0.0)
    )


def test_graph_heatmap_boxes_wrong_edges_and_caps_colour(tmp_path) -> None:
    from cdl.plots import graph_heatmap, wrong_edges

    truth = _truth_3()
    seed0 = np.where(truth, 0.5, 0.001)
    seed0[2, 2] = 0.0  # diagonal: never boxed
    seed1 = seed0.copy()
    seed1[2, 1] = 0.01  # false negative at row 2, column 1
    seed1[0, 2] = 0.2  # false positive at row 0, column 2
    names = ["a", "b", "c"]
    path = tmp_path / "graph.png"
    fig = graph_heatmap([seed0, seed1], truth, threshold=0.1, names=names, path=path)
    assert path.stat().st_size > 1000
    axes = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title().split(" (")[0] for ax in axes] == ["ground truth", "seed 0", "seed 1"]
    assert _red_boxes(axes[0]) == [] and _red_boxes(axes[1]) == []
    # (x, y) = (column, row) of each boxed cell.
    assert _red_boxes(axes[2]) == [(1.0, 2.0), (2.0, 0.0)]
    assert "threshold 0.1, 2 wrong" in axes[2].get_title()
    assert wrong_edges(seed1, truth, 0.1).sum() == 2
    image = axes[1].images[0]
    assert image.get_array().max() == pytest.approx(0.1)  # capped at the threshold
    assert image.get_clim() == (0.0, 0.1)
    assert [t.get_text() for t in axes[1].get_xticklabels()] == [*names, "action"]
    assert [t.get_text() for t in axes[1].get_yticklabels()] == names


def test_graph_heatmap_bad_input() -> None:
    from cdl.plots import graph_heatmap

    with pytest.raises(ValueError, match="shape"):
        graph_heatmap(np.zeros((3, 3)), threshold=0.1)
    with pytest.raises(ValueError, match="names has 2 entries"):
        graph_heatmap(np.zeros((3, 4)), threshold=0.1, names=["a", "b"])
    with pytest.raises(ValueError, match="2 thresholds for 1"):
        graph_heatmap(np.zeros((3, 4)), threshold=[0.1, 0.2])
    with pytest.raises(ValueError, match="truth has shape"):
        graph_heatmap(np.zeros((3, 4)), np.zeros((2, 3), bool), threshold=0.1)


def test_prediction_bars_print_means(tmp_path) -> None:
    from cdl.plots import prediction_bars

    results = {"cdl": {"ID": [0.9, 0.95], "OOD": [0.9, 0.93]}, "mlp": {"ID": [0.9], "OOD": [0.2]}}
    fig = prediction_bars(results, path=tmp_path / "bars.png")
    ax = fig.axes[0]
    texts = sorted(t.get_text() for t in ax.texts)
    assert texts == sorted(["0.925", "0.915", "0.9", "0.2"])
    assert len(ax.patches) == 4
    assert (tmp_path / "bars.png").exists()


def test_kstep_and_learning_curves(tmp_path) -> None:
    from cdl.plots import kstep_curves, learning_curves

    curves = {
        "ID": {"cdl": np.full((3, 5), 0.9), "gnn": np.linspace(0.9, 0.8, 5)},
        "sigma=1000": {"cdl": np.full((3, 5), 0.9), "gnn": np.full(5, 0.3)},
    }
    fig = kstep_curves(curves, path=tmp_path / "k.png")
    assert [ax.get_title() for ax in fig.axes] == ["ID", "sigma=1000"]
    assert len(fig.axes[0].lines) == 2
    np.testing.assert_allclose(fig.axes[1].lines[1].get_ydata(), 0.3)
    histories = {
        "cdl": [{"step": [0, 10, 20], "f1": [0.1, 0.5, 1.0], "eval_log_prob": [-3, -2, -1]}],
        "mlp": [{"step": [0, 10, 20], "eval_log_prob": [-3, -2.5, -2]}],
    }
    fig = learning_curves(histories, path=tmp_path / "lc.png")
    assert len(fig.axes[0].lines) == 1  # mlp has no graph F1
    assert len(fig.axes[1].lines) == 2
    assert (tmp_path / "lc.png").exists()
