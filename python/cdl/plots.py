"""Figures of the paper's evaluation (App. D), as PNG files drawn with matplotlib.

* :func:`graph_heatmap` -- the causal-graph figures (App. D.2.1): the ground truth beside the
  learned ``(d, d + 1)`` scores of each seed (CMI for CDL, edge probabilities for Reg). Row =
  effect ``s_j(t+1)``, column = cause ``s_i(t)`` or the action. Darker means a smaller score; the
  colour is capped at the threshold so that every inferred edge (``score >= threshold``) shows in
  the same brightest colour, and the threshold is printed above each panel. Wrong edges (false
  positives and false negatives, off the diagonal: the diagonal is present by Assumption A3 and
  excluded from every metric) are boxed in red.
* :func:`prediction_bars` -- 1-step prediction on in-distribution (ID) vs out-of-distribution
  (OOD) states per method, the mean printed on each bar (Fig. 6).
* :func:`kstep_curves` -- k-step prediction (k = 1..K), one panel per condition (ID, then each
  OOD noise scale sigma), one line per method (App. D.2.2).
* :func:`learning_curves` -- graph F1 and held-out log-likelihood over training steps.
* :func:`score_vs_bound` -- each true edge's learned CMI against the upper bound on its true CMI
  (:func:`cdl.eval.cmi_upper_bound`), log-log, with the threshold drawn on both axes: points left
  of the vertical line are edges no estimator finds at that threshold, points below the
  horizontal line right of it are the learner's misses.

Every function returns the :class:`matplotlib.figure.Figure` and, given ``path``, also saves it.
They use the object-oriented API only (no ``pyplot`` state), so they are safe in worker processes
without a display.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

__all__ = [
    "graph_heatmap",
    "kstep_curves",
    "learning_curves",
    "prediction_bars",
    "task_curves",
    "wrong_edges",
]

#: One colour per method, shared by all figures so that a method looks the same everywhere.
METHOD_COLORS: dict[str, str] = {
    "cdl": "#1f77b4",
    "reg": "#ff7f0e",
    "modular": "#2ca02c",
    "gnn": "#d62728",
    "mlp": "#9467bd",
}


_LABEL_TO_METHOD = {"monolithic": "mlp"}


def _color(method: str, index: int) -> str:
    key = method.lower()
    key = _LABEL_TO_METHOD.get(key, key)
    if key in METHOD_COLORS:
        return METHOD_COLORS[key]
    palette = ["#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"]
    return palette[index % len(palette)]


def _save(fig: Figure, path: str | Path | None) -> Figure:
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120, bbox_inches="tight")
    return fig


def _as_score_list(
    scores: npt.ArrayLike | Sequence[npt.ArrayLike],
) -> list[npt.NDArray[np.float64]]:
    if isinstance(scores, (list, tuple)) and np.ndim(scores[0]) == 2:
        out = [np.asarray(s, dtype=np.float64) for s in scores]
    else:
        arr = np.asarray(scores, dtype=np.float64)
        out = list(arr) if arr.ndim == 3 else [arr]
    for i, s in enumerate(out):
        if s.ndim != 2 or s.shape[1] != s.shape[0] + 1:
            raise ValueError(f"scores[{i}] must have shape (d, d + 1), got shape {s.shape}")
        if s.shape != out[0].shape:
            raise ValueError(f"scores[{i}] has shape {s.shape}, scores[0] has {out[0].shape}")
    return out


def wrong_edges(
    scores: npt.ArrayLike, truth: npt.ArrayLike, threshold: float
) -> npt.NDArray[np.bool_]:
    """Boolean ``(d, d + 1)`` mask of false positives and false negatives off the diagonal."""
    s, t = np.asarray(scores), np.asarray(truth, dtype=bool)
    wrong = (s >= threshold) != t
    d = t.shape[0]
    wrong[np.arange(d), np.arange(d)] = False
    return wrong


def _draw_matrix(
    fig: Figure,
    ax: Axes,
    values: np.ndarray,
    vmax: float,
    title: str,
    row_names: Sequence[str],
    col_names: Sequence[str],
    wrong: np.ndarray | None,
) -> None:
    d = values.shape[0]
    image = ax.imshow(
        np.minimum(values, vmax), cmap="gray", vmin=0.0, vmax=vmax, interpolation="nearest"
    )
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.03)
    size = 6 if d > 12 else 8
    ax.set_xticks(range(d + 1), list(col_names), rotation=90, fontsize=size)
    ax.set_yticks(range(d), list(row_names), fontsize=size)
    ax.set_xlabel("cause (t)", fontsize=8)
    ax.set_ylabel("effect (t + 1)", fontsize=8)
    ax.set_title(title, fontsize=9)
    if wrong is not None:
        for j, i in zip(*np.nonzero(wrong), strict=True):
            ax.add_patch(
                Rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=1.5)
            )


def graph_heatmap(
    scores: npt.ArrayLike | Sequence[npt.ArrayLike],
    truth: npt.ArrayLike | None = None,
    *,
    threshold: float | Sequence[float],
    names: Sequence[str] | None = None,
    titles: Sequence[str] | None = None,
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Heatmaps of learned graph scores (one per seed), beside the ground truth if given.

    ``scores`` is one ``(d, d + 1)`` matrix or a list of them; ``threshold`` one value or one per
    matrix; ``names`` the ``d`` state-variable names (the last column is labelled ``action``);
    ``titles`` one label per matrix (default ``seed i``). With ``truth`` (boolean ``(d, d + 1)``)
    the ground truth comes first and wrong edges are boxed in red.
    """
    mats = _as_score_list(scores)
    d = mats[0].shape[0]
    thresholds = (
        [float(threshold)] * len(mats)
        if isinstance(threshold, (int, float))
        else [float(t) for t in threshold]
    )
    if len(thresholds) != len(mats):
        raise ValueError(f"got {len(thresholds)} thresholds for {len(mats)} score matrices")
    if any(not t > 0 for t in thresholds):
        raise ValueError(f"thresholds must be > 0 (the colour is capped at them), got {thresholds}")
    row_names = list(names) if names is not None else [f"s{i}" for i in range(d)]
    if len(row_names) != d:
        raise ValueError(f"names has {len(row_names)} entries, the graph has d = {d} rows")
    col_names = [*row_names, "action"]
    labels = list(titles) if titles is not None else [f"seed {i}" for i in range(len(mats))]
    if len(labels) != len(mats):
        raise ValueError(f"got {len(labels)} titles for {len(mats)} score matrices")
    truth_arr = None
    if truth is not None:
        truth_arr = np.asarray(truth)
        if truth_arr.shape != (d, d + 1):
            raise ValueError(f"truth has shape {truth_arr.shape}, scores have {(d, d + 1)}")
        truth_arr = truth_arr.astype(bool)
    panels = len(mats) + (truth_arr is not None)
    ncols = math.ceil(math.sqrt(panels))
    nrows = math.ceil(panels / ncols)
    side = 1.5 + 0.22 * (d + 1)
    fig = Figure(figsize=(ncols * (side + 1.0), nrows * side + (0.4 if title else 0.0)))
    index = 1
    if truth_arr is not None:
        ax = fig.add_subplot(nrows, ncols, index)
        _draw_matrix(
            fig, ax, truth_arr.astype(float), 1.0, "ground truth", row_names, col_names, None
        )
        index += 1
    for mat, thr, label in zip(mats, thresholds, labels, strict=True):
        ax = fig.add_subplot(nrows, ncols, index)
        wrong = wrong_edges(mat, truth_arr, thr) if truth_arr is not None else None
        extra = f", {int(wrong.sum())} wrong" if wrong is not None else ""
        _draw_matrix(
            fig, ax, mat, thr, f"{label} (threshold {thr:.3g}{extra})", row_names, col_names, wrong
        )
        index += 1
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _mean_std(values: Sequence[float] | npt.ArrayLike) -> tuple[float, float]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std())


def prediction_bars(
    results: Mapping[str, Mapping[str, Sequence[float]]],
    *,
    ylabel: str = "1-step accuracy",
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Grouped bars: for each method, one bar per condition (e.g. ``"ID"``, ``"OOD"``).

    ``results[method][condition]`` holds one value per seed; bars show the mean with a standard
    deviation error bar and the mean printed on top.
    """
    methods = list(results)
    if not methods:
        raise ValueError("results is empty: nothing to plot")
    conditions: list[str] = []
    for m in methods:
        conditions += [c for c in results[m] if c not in conditions]
    width = 0.8 / max(1, len(conditions))
    fig = Figure(figsize=(1.4 + 1.1 * len(methods) * max(1, len(conditions)) / 2, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    hatches = ["", "//", "..", "xx", "\\\\"]
    for ci, cond in enumerate(conditions):
        for mi, m in enumerate(methods):
            mean, std = _mean_std(results[m].get(cond, []))
            if math.isnan(mean):
                continue
            x = mi + (ci - (len(conditions) - 1) / 2) * width
            ax.bar(
                x,
                mean,
                width * 0.95,
                yerr=std,
                color=_color(m, mi),
                hatch=hatches[ci % len(hatches)],
                edgecolor="black",
                linewidth=0.5,
                capsize=2,
                label=cond if mi == 0 else None,
            )
            ax.text(x, mean + std, f"{mean:.3g}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(methods)), methods)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def kstep_curves(
    curves: Mapping[str, Mapping[str, npt.ArrayLike]],
    *,
    ylabel: str = "accuracy",
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """One panel per condition, one line per method: the k-step metric, mean +- std over seeds.

    ``curves[condition][method]`` is an array ``[seeds, K]`` (or ``[K]``) of the k = 1..K metric.
    """
    conditions = list(curves)
    if not conditions:
        raise ValueError("curves is empty: nothing to plot")
    fig = Figure(figsize=(3.0 * len(conditions) + 0.5, 3.2))
    axes = [fig.add_subplot(1, len(conditions), 1)]
    for i in range(1, len(conditions)):  # one y scale, so that ID and OOD compare at a glance
        axes.append(fig.add_subplot(1, len(conditions), i + 1, sharey=axes[0]))
    for ax, cond in zip(axes, conditions, strict=True):
        for mi, (method, values) in enumerate(curves[cond].items()):
            arr = np.atleast_2d(np.asarray(values, dtype=np.float64))
            k = np.arange(1, arr.shape[1] + 1)
            mean, std = arr.mean(axis=0), arr.std(axis=0)
            color = _color(method, mi)
            ax.plot(k, mean, marker="o", markersize=3, color=color, label=method)
            ax.fill_between(k, mean - std, mean + std, color=color, alpha=0.2)
            ax.set_xticks(k)
        ax.set_title(cond, fontsize=9)
        ax.set_xlabel("prediction step k")
    axes[0].set_ylabel(ylabel)
    axes[-1].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def learning_curves(
    histories: Mapping[str, Sequence[Mapping[str, npt.ArrayLike]]],
    *,
    keys: Sequence[tuple[str, str]] = (("f1", "graph F1"), ("eval_log_prob", "held-out log p")),
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Training curves: one panel per ``(key, label)`` in ``keys``, one line per seed and method.

    ``histories[method]`` is a list (one per seed) of mappings with a ``"step"`` array and one
    array per key; keys a run did not log (graph F1 for a method without a graph) are skipped.
    """
    if not histories:
        raise ValueError("histories is empty: nothing to plot")
    fig = Figure(figsize=(3.6 * len(keys) + 0.5, 3.2))
    axes = [fig.add_subplot(1, len(keys), i + 1) for i in range(len(keys))]
    for ax, (key, label) in zip(axes, keys, strict=True):
        for mi, (method, runs) in enumerate(histories.items()):
            labelled = False
            for run in runs:
                if key not in run or "step" not in run:
                    continue
                steps = np.asarray(run["step"], dtype=np.float64)
                values = np.asarray(run[key], dtype=np.float64)
                ax.plot(
                    steps,
                    values,
                    color=_color(method, mi),
                    alpha=0.8,
                    linewidth=1.0,
                    label=None if labelled else method,
                )
                labelled = True
        ax.set_xlabel("training step")
        ax.set_ylabel(label)
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def score_vs_bound(
    scores: npt.ArrayLike,
    bound: npt.ArrayLike,
    truth: npt.ArrayLike,
    threshold: float,
    *,
    stderr: npt.ArrayLike | None = None,
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Learned scores against the CMI upper bound for every true off-diagonal edge.

    All matrices are ``(d, d + 1)``; ``stderr`` (optional) draws horizontal error bars of 3
    standard errors. Each point is marked by where it falls: found (score >= threshold),
    missed but not ruled out (bound >= threshold), or undetectable (bound < threshold).
    """
    s = np.asarray(scores, dtype=np.float64)
    b = np.asarray(bound, dtype=np.float64)
    t = np.asarray(truth, dtype=bool)
    if s.ndim != 2 or s.shape[1] != s.shape[0] + 1:
        raise ValueError(f"scores must have shape (d, d + 1), got {s.shape}")
    if b.shape != s.shape or t.shape != s.shape:
        raise ValueError(f"bound and truth must have the shape of scores {s.shape}")
    if not threshold > 0.0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    d = s.shape[0]
    edges = t & ~np.eye(d, d + 1, dtype=bool)
    floor = threshold / 100.0
    x, y = np.maximum(b[edges], floor), np.maximum(s[edges], floor)
    err = None if stderr is None else 3.0 * np.asarray(stderr, dtype=np.float64)[edges]
    fig = Figure(figsize=(4.6, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    groups = (
        ("found", y >= threshold, "#2ca02c", "o"),
        ("missed, bound >= threshold", (y < threshold) & (x >= threshold), "#d62728", "s"),
        ("undetectable (bound < threshold)", (x < threshold) & (y < threshold), "#7f7f7f", "x"),
    )
    for label, sel, color, marker in groups:
        if not sel.any():
            continue
        ax.errorbar(
            x[sel],
            y[sel],
            xerr=None if err is None else err[sel],
            fmt=marker,
            color=color,
            markersize=4,
            elinewidth=0.6,
            label=f"{label} ({int(sel.sum())})",
        )
    top = max(float(x.max()), float(y.max()), threshold) * 1.5
    ax.plot([floor, top], [floor, top], color="black", linewidth=0.6, linestyle=":")
    ax.axvline(threshold, color="black", linewidth=0.8, linestyle="--")
    ax.axhline(threshold, color="black", linewidth=0.8, linestyle="--")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(floor, top)
    ax.set_ylim(floor, top)
    ax.set_xlabel("upper bound on the true CMI")
    ax.set_ylabel("learned score")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title or f"true edges, threshold {threshold:g}", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def task_curves(
    curves: Mapping[str, Sequence[tuple[npt.ArrayLike, npt.ArrayLike]]],
    *,
    references: Mapping[str, float] | None = None,
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Task learning curves (the paper's Figs. 7 and 24): episode reward against environment
    steps, one line per method (the mean over seeds) with a band of one standard deviation.

    ``curves[method]`` is a list (one per seed) of ``(env_steps, episode_reward)`` arrays; seeds
    are averaged on the steps they share. ``references`` draws horizontal lines (e.g. the
    true-simulator planner's and random actions' ID rewards)."""
    if not curves:
        raise ValueError("curves is empty: nothing to plot")
    fig = Figure(figsize=(5.2, 3.4))
    ax = fig.add_subplot(1, 1, 1)
    for mi, (method, runs) in enumerate(curves.items()):
        pairs = [
            (np.asarray(s, dtype=np.float64), np.asarray(r, dtype=np.float64)) for s, r in runs
        ]
        pairs = [(s, r) for s, r in pairs if len(s)]
        if not pairs:
            continue
        steps = pairs[0][0]
        for s, _ in pairs[1:]:
            steps = np.intersect1d(steps, s)
        if not len(steps):
            continue
        values = np.stack([r[np.searchsorted(s, steps)] for s, r in pairs])
        mean, std = values.mean(axis=0), values.std(axis=0)
        color = _color(method, mi)
        ax.plot(steps, mean, color=color, marker="o", markersize=3, label=method)
        if len(pairs) > 1:
            ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, linewidth=0)
    for ri, (name, value) in enumerate((references or {}).items()):
        ax.axhline(value, color="0.3", linestyle=("--", ":", "-.")[ri % 3], linewidth=1, label=name)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode reward")
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)
