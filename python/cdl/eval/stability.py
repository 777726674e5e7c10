"""How much to trust a graph learned without a ground truth (a user's own data).

* :func:`heldout_log_likelihood` -- mean log-likelihood of each variable on held-out
  transitions under the model's inference-time predictor (for CDL the causal one);
* :func:`edge_confidence` -- for CDL, the fraction of bootstrap resamples of held-out blocks
  in which each edge's CMI clears the threshold: near 0 or 1 where the held-out data decide
  the edge, near 0.5 where they do not;
* :func:`graph_stability` -- agreement of the graphs of several runs (seeds, or training
  sets): the frequency of each edge, the share of edges on which all runs agree, and the mean
  pairwise structural Hamming distance (``cdl stability RUN_DIR ...``).

The diagonal (Assumption A3) is left out of every count.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

__all__ = [
    "GraphStability",
    "edge_confidence",
    "graph_stability",
    "heldout_log_likelihood",
    "stability_of_runs",
]


def _tensors(dataset: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        torch.from_numpy(dataset.obs),
        torch.from_numpy(dataset.action),
        torch.from_numpy(dataset.next_obs),
    )


def heldout_log_likelihood(model: Any, dataset: Any, batch_size: int = 4096) -> dict[str, float]:
    """``{variable name: mean log p(s_j' | s, a)}`` over the transitions of ``dataset`` (a
    :class:`~cdl.data.TransitionDataset`), and ``"total"``: their sum (nats per transition)."""
    if len(dataset) == 0:
        raise ValueError("dataset has no transitions")
    obs, action, next_obs = _tensors(dataset)
    total = torch.zeros(len(model.spec), dtype=torch.float64)
    with torch.no_grad():
        for start in range(0, len(dataset), batch_size):
            rows = slice(start, start + batch_size)
            lp = model.log_prob(obs[rows], action[rows], next_obs[rows])
            total += lp.to(torch.float64).sum(dim=0)
    mean = (total / len(dataset)).tolist()
    out = {name: float(v) for name, v in zip(model.spec.names, mean, strict=True)}
    out["total"] = float(sum(mean))
    return out


def edge_confidence(
    model: Any,
    dataset: Any,
    *,
    resamples: int = 200,
    block: int = 256,
    seed: int = 0,
) -> npt.NDArray[np.float64] | None:
    """``(d, d + 1)``: for each edge, the fraction of ``resamples`` bootstrap resamples (of
    ``block``-transition blocks of ``dataset``, drawn with replacement) whose mean CMI is at
    least the model's threshold. ``None`` for a model without per-batch CMI (``cmi_batch``).
    The weights are those of the trained model; what varies is only the held-out sample, so
    this measures how well the data determine each edge, not how training varies (for that:
    :func:`graph_stability` over seeds)."""
    if not hasattr(model, "cmi_batch") or model.threshold is None:
        return None
    if resamples < 1 or block < 1:
        raise ValueError(f"resamples and block must be >= 1, got {resamples} and {block}")
    obs, action, next_obs = _tensors(dataset)
    n = len(dataset)
    if n < block:
        block = n
    blocks = []
    with torch.no_grad():
        for start in range(0, n - block + 1, block):
            rows = slice(start, start + block)
            blocks.append(model.cmi_batch(obs[rows], action[rows], next_obs[rows]).double())
    per_block = torch.stack(blocks).numpy()  # [m, d, d + 1]
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(per_block), size=(resamples, len(per_block)))
    means = per_block[picks].mean(axis=1)  # [resamples, d, d + 1]
    confidence = (means >= model.threshold).mean(axis=0)
    d = confidence.shape[0]
    confidence[np.arange(d), np.arange(d)] = 1.0
    return np.asarray(confidence, dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class GraphStability:
    """Agreement of the graphs of several runs (:func:`graph_stability`)."""

    edge_frequency: npt.NDArray[np.float64]
    """``(d, d + 1)``: the fraction of runs that have each edge."""
    agreement: float
    """The share of possible edges (diagonal excluded) on which every run agrees: 1 when all
    graphs are equal. The stability score."""
    mean_pairwise_shd: float
    """Mean number of edges in which two runs differ."""
    runs: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "edge_frequency": self.edge_frequency.tolist(),
            "agreement": self.agreement,
            "mean_pairwise_shd": self.mean_pairwise_shd,
            "runs": self.runs,
        }


def graph_stability(graphs: Sequence[npt.ArrayLike]) -> GraphStability:
    """:class:`GraphStability` of two or more boolean ``(d, d + 1)`` graphs."""
    stack = np.array([np.asarray(g, dtype=bool) for g in graphs])
    if stack.ndim != 3 or len(stack) < 2 or stack.shape[2] != stack.shape[1] + 1:
        raise ValueError(
            f"graphs must be two or more (d, d + 1) graphs of one shape, got {stack.shape}"
        )
    r, d = stack.shape[0], stack.shape[1]
    off = ~np.eye(d, d + 1, dtype=bool)
    frequency = stack.mean(axis=0)
    unanimous = (frequency == 0) | (frequency == 1)
    shd = [
        int(np.count_nonzero((stack[i] != stack[j]) & off))
        for i in range(r)
        for j in range(i + 1, r)
    ]
    return GraphStability(
        edge_frequency=frequency,
        agreement=float(unanimous[off].mean()),
        mean_pairwise_shd=float(np.mean(shd)),
        runs=r,
    )


def stability_of_runs(run_dirs: Sequence[str | os.PathLike[str]]) -> GraphStability:
    """:func:`graph_stability` of the graphs in the ``result.json`` of training runs."""
    graphs = []
    for run in run_dirs:
        path = Path(run) / "result.json"
        try:
            graph = json.loads(path.read_text())["graph"]
        except FileNotFoundError:
            raise ValueError(f"{run} is not a finished training run: no {path}") from None
        except (OSError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable training result ({exc})") from exc
        if graph is None:
            raise ValueError(f"{path}: the method learns no graph")
        graphs.append(graph)
    return graph_stability(graphs)
