"""Evaluation of a training run directory (``cdl eval DIR``) and its learning curves.

:func:`evaluate` reads a run written by :func:`cdl.train.train` (``train_config.json``, the newest
checkpoint, the transition data) and adds an ``"evaluation"`` section to ``DIR/result.json``:

* ``num_parameters`` -- trainable scalars of the model (for fair comparisons);
* ``graph`` -- for methods with a graph and an env with a known ground truth:
  :func:`cdl.eval.metrics.score_metrics` of the ``(d, d + 1)`` scores, i.e. accuracy, precision,
  recall and F1 at the method's threshold, ROC AUC, and the same metrics at the best-F1 threshold
  of a linear search (the paper's protocol, App. D.2.1). The diagonal is excluded (see
  :mod:`cdl.eval.metrics`);
* ``prediction`` -- k-step ID and OOD prediction (:mod:`cdl.eval.prediction`) from
  ``num_starts`` start states of the run's held-out episodes (the same 10% split by episode that
  training held out);
* ``cmi_bound`` -- only with ``cmi_bound_samples`` (``cdl eval --cmi-bound N``):
  :func:`cmi_bound_section`, an upper bound on the environment's true CMI of every edge
  (:mod:`cdl.eval.oracle`), the true edges no estimator can find at the run's threshold, and
  the learned graph's misses with their bounds.

The start states and the OOD noise depend only on the held-out data and ``seed``, and the model is
evaluated in inference mode, so evaluating a run twice gives the same numbers (and every method
trained on the same data is scored on the same states).

:class:`CurveLogger` is a training callback that appends graph F1 and the held-out
log-likelihood to ``DIR/curves.jsonl`` during training (used by ``cdl reproduce``);
:func:`read_curves` reads it back for :func:`cdl.plots.learning_curves`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cdl._io import DirLock, atomic_json
from cdl.data import TransitionDataset
from cdl.eval.metrics import graph_metrics, off_diagonal_mask, score_metrics
from cdl.eval.prediction import evaluate_prediction, protocol_for, sample_segments
from cdl.models import DynamicsModel
from cdl.models.predictor import num_parameters

__all__ = ["CurveLogger", "evaluate", "heldout_data", "read_curves"]

CURVES = "curves.jsonl"


def _train_config(run_dir: Path) -> Any:
    from cdl.train import TrainConfig

    return TrainConfig.from_run(run_dir)


def _run_dataset(run: Path, config: Any) -> TransitionDataset:
    """The whole dataset a run trained on (``--data``, or the one it collected into DIR/data,
    which must carry the run's identity)."""
    if config.data:
        return TransitionDataset.load(config.data)
    from cdl.data.dataset import read_spec
    from cdl.train.run_dir import read_identity

    recorded = read_identity(run)
    found = read_spec(run / "data").get("run")
    if recorded is not None and found != recorded:
        raise ValueError(
            f"{run / 'data'} was collected for another run (identity {found}, the run "
            f"directory's {recorded})"
        )
    return TransitionDataset.load(run / "data")


def heldout_data(run_dir: str | os.PathLike[str]) -> TransitionDataset:
    """The held-out episodes of a run: its dataset split exactly as training split it."""
    run = Path(run_dir)
    config = _train_config(run)
    return _run_dataset(run, config).split(config.heldout_fraction, seed=config.seed)[1]


def _read_result(run: Path) -> dict[str, Any]:
    """A finished run's ``result.json``; ValueError when it has none."""
    from cdl.models.base import read_json
    from cdl.train.run_dir import read_identity, run_id

    path = run / "result.json"
    if not path.exists():
        raise ValueError(f"{run} has no result.json: train it first (cdl train --out {run})")
    result = read_json(path, "a training result")
    stored = result.get("run")
    if stored is not None:
        recorded = read_identity(run)
        expected = recorded or {
            "run_id": run_id(_train_config(run)),
            "env_params": stored.get("env_params"),
        }
        if stored != expected:
            raise ValueError(
                f"{path} belongs to another run (identity {stored}, the run directory's "
                f"{expected}): train the run again"
            )
    return result


def _truth(result: dict[str, Any]) -> npt.NDArray[np.bool_] | None:
    truth = result.get("ground_truth")
    return None if truth is None else np.asarray(truth, dtype=bool)


def evaluate(
    run_dir: str | os.PathLike[str],
    *,
    num_starts: int = 5000,
    horizon: int = 5,
    seed: int = 0,
    cmi_bound_samples: int = 0,
) -> dict[str, Any]:
    """Evaluate the run in ``run_dir`` and store the numbers in its ``result.json``.

    With ``cmi_bound_samples`` > 0 the section also gets ``"cmi_bound"``
    (:func:`cmi_bound_section`). Returns the ``"evaluation"`` section. Raises ``ValueError`` when
    ``run_dir`` is not a finished run (no ``result.json`` or checkpoint) or one of its files is
    unreadable, non-finite or of another run. The run directory is locked while evaluating
    (:class:`cdl._io.DirLock`).
    """
    run = Path(run_dir)
    if not run.is_dir():
        raise ValueError(f"{run} is not a run directory (it does not exist)")
    with DirLock(run, "run directory"):
        return _evaluate(run, num_starts, horizon, seed, cmi_bound_samples)


def _evaluate(
    run: Path, num_starts: int, horizon: int, seed: int, cmi_bound_samples: int
) -> dict[str, Any]:
    from cdl.train import load_run

    result = _read_result(run)
    config = _train_config(run)
    model = load_run(run)
    model.eval()
    heldout = heldout_data(run)
    if heldout.spec != model.spec:
        raise ValueError(f"the data of {run} does not match its model's variables")
    truth = _truth(result)
    evaluation: dict[str, Any] = {
        "method": model.name,
        "num_parameters": num_parameters(model),
        "seed": seed,
    }
    scores = model.graph_scores()
    if scores is not None and truth is not None and model.threshold is not None:
        evaluation["graph"] = {
            k: float(v) for k, v in score_metrics(scores, truth, model.threshold).items()
        }
    protocol = protocol_for(config.env, model.spec)
    segments = sample_segments(
        heldout.obs,
        heldout.action,
        heldout.next_obs,
        heldout.episode,
        num_starts=num_starts,
        horizon=horizon,
        seed=seed,
    )
    evaluation["prediction"] = evaluate_prediction(model, segments, protocol, seed=seed)
    if cmi_bound_samples:
        evaluation["cmi_bound"] = cmi_bound_section(run, cmi_bound_samples, seed=seed)
    result["evaluation"] = evaluation
    atomic_json(run / "result.json", result)
    return evaluation


def cmi_bound_section(
    run_dir: str | os.PathLike[str],
    samples: int = 4000,
    replicas: int = 32,
    seed: int = 0,
    weights: str = "fitted",
) -> dict[str, Any]:
    """What the run's environment allows at its threshold: :func:`cdl.eval.oracle.cmi_upper_bound`
    (with ``weights``, by default the fitted ones, the tighter bound) on ``samples`` random
    transitions of the run's dataset, set against the learned scores.

    Keys: ``bound`` and ``stderr`` (``(d, d + 1)`` lists), ``samples``, ``weights``, ``threshold``,
    ``undetectable`` (true off-diagonal edges whose bound is below the threshold by more than 3
    standard errors: no consistent CMI estimator finds them at this threshold),
    ``max_accuracy`` (the accuracy a learner that finds every other edge and no false one would
    reach), and ``missed`` (true edges the learned graph lacks, with score and bound). Each edge
    is ``{"effect", "cause", "score", "bound", "stderr"}``. Also draws
    :func:`cdl.plots.score_vs_bound` into ``run_dir/cmi_bound.png``.
    """
    from cdl.eval.oracle import cmi_upper_bound
    from cdl.train.run_dir import build_env

    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2:
        raise ValueError(f"samples must be an integer >= 2, got {samples!r}")
    run = Path(run_dir)
    result = _read_result(run)
    truth = _truth(result)
    if truth is None:
        raise ValueError(f"{run}'s environment has no ground truth to bound")
    config = _train_config(run)
    env = build_env(config, run)
    data = _run_dataset(run, config)
    rows = np.sort(np.random.default_rng(seed).permutation(len(data))[:samples])
    bound, stderr = cmi_upper_bound(
        env,
        data.obs[rows],
        data.action[rows],
        replicas=replicas,
        seed=seed,
        weights=weights,
        return_stderr=True,
    )
    scores = np.asarray(result["scores"], dtype=np.float64)
    threshold = float(result["threshold"])
    names = [*result["variables"], "action"]
    off = off_diagonal_mask(truth.shape[0])

    def edges(mask: npt.NDArray[np.bool_]) -> list[dict[str, Any]]:
        return [
            {
                "effect": names[j],
                "cause": names[i],
                "score": float(scores[j, i]),
                "bound": float(bound[j, i]),
                "stderr": float(stderr[j, i]),
            }
            for j, i in np.argwhere(mask)
        ]

    undetectable = truth & off & (bound + 3.0 * stderr < threshold)
    from cdl.plots import score_vs_bound

    score_vs_bound(
        scores,
        bound,
        truth,
        threshold,
        stderr=stderr,
        title=f"{run.name}: learned CMI vs upper bound ({weights} weights)",
        path=run / "cmi_bound.png",
    )
    return {
        "samples": len(rows),
        "weights": weights,
        "threshold": threshold,
        "bound": bound.tolist(),
        "stderr": stderr.tolist(),
        "undetectable": edges(undetectable),
        "max_accuracy": float(1.0 - undetectable.sum() / off.sum()),
        "missed": edges(truth & off & (scores < threshold)),
    }


class CurveLogger:
    """Training callback: every ``every`` updates append ``{"step", "f1", "eval_log_prob"}`` to
    ``run_dir/curves.jsonl``.

    ``eval_log_prob`` is the held-out log-likelihood ``sum_j log p(s_j' | s, a)`` of the model's
    inference predictor, averaged over ``num_rows`` fixed held-out transitions; ``f1`` is the
    graph F1 against the ground truth (methods with a graph only). It uses no random numbers of
    the training loop, so a run with the logger trains exactly like one without.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        every: int,
        truth: npt.NDArray[np.bool_] | None = None,
        num_rows: int = 128,
    ) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.run_dir = Path(run_dir)
        self.every = every
        self.truth = truth
        self.num_rows = num_rows
        self._batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def _heldout_batch(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self._batch is None:
            data = heldout_data(self.run_dir)
            rows = np.random.default_rng(0).permutation(len(data))[: self.num_rows]
            rows.sort()
            self._batch = (
                torch.from_numpy(data.obs[rows]),
                torch.from_numpy(data.action[rows]),
                torch.from_numpy(data.next_obs[rows]),
            )
        return self._batch

    def __call__(self, step: int, model: DynamicsModel, info: dict[str, float]) -> None:
        if step % self.every:
            return
        record: dict[str, float] = {"step": step}
        was_training = model.training
        model.eval()
        with torch.no_grad():
            lp = model.log_prob(*self._heldout_batch())
        model.train(was_training)
        record["eval_log_prob"] = float(lp.double().sum(dim=1).mean())
        graph = model.causal_graph()
        if graph is not None and self.truth is not None:
            record["f1"] = float(graph_metrics(graph, self.truth)["f1"])
        with open(self.run_dir / CURVES, "a") as fh:
            fh.write(json.dumps(record) + "\n")


def read_curves(run_dir: str | os.PathLike[str]) -> dict[str, npt.NDArray[np.float64]]:
    """``curves.jsonl`` as arrays (``"step"`` and one per logged key), sorted by step; a step
    logged twice (a resumed run repeats the steps after its last checkpoint) keeps its last
    record. Empty dict when the run has no curves."""
    path = Path(run_dir) / CURVES
    if not path.exists():
        return {}
    records: dict[int, dict[str, float]] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            records[int(rec["step"])] = rec
    steps = sorted(records)
    keys = sorted({k for r in records.values() for k in r} - {"step"})
    out = {"step": np.asarray(steps, dtype=np.float64)}
    for key in keys:
        if all(key in records[s] for s in steps):
            out[key] = np.asarray([records[s][key] for s in steps], dtype=np.float64)
    return out


def summary_line(evaluation: dict[str, Any]) -> str:
    """One line of numbers: parameters, graph metrics, 1-step ID / OOD prediction."""
    parts = [f"{evaluation['method']:>8}", f"{evaluation['num_parameters']:>9,} params"]
    graph = evaluation.get("graph")
    if graph:
        parts.append(
            f"graph acc {graph['accuracy']:.3f} F1 {graph['f1']:.3f} "
            f"(best-F1 threshold {graph['best_threshold']:.3g}: acc {graph['best_accuracy']:.3f} "
            f"F1 {graph['best_f1']:.3f}) AUC {graph['roc_auc']:.3f}"
        )
    pred = evaluation["prediction"]
    metric = pred["metric"]
    text = f"1-step {metric}: ID {pred['id'][metric][0]:.3f}"
    for sigma, scores in pred["ood"].items():
        text += f", OOD sigma={sigma} {scores[metric][0]:.3f}"
    parts.append(text)
    return "  ".join(parts)


def main(args: Any) -> int:
    """``cdl eval DIR ...``: evaluate each run and print one summary line per run."""
    for run in args.runs:
        evaluation = evaluate(
            run,
            num_starts=args.num_starts,
            horizon=args.horizon,
            seed=args.seed,
            cmi_bound_samples=args.cmi_bound,
        )
        print(f"{run}: {summary_line(evaluation)}")
        if "cmi_bound" in evaluation:
            print(bound_summary(evaluation["cmi_bound"]))
    return 0


def bound_summary(section: dict[str, Any]) -> str:
    """Lines describing a :func:`cmi_bound_section`."""
    thr = section["threshold"]
    lines = [
        f"  CMI upper bound ({section['samples']} transitions, {section['weights']} weights): "
        f"{len(section['undetectable'])} true edges below epsilon {thr:g} "
        f"(max accuracy {section['max_accuracy'] * 100:.2f}%)"
    ]
    for e in section["undetectable"]:
        lines.append(f"    undetectable: {e['cause']} -> {e['effect']}: bound {e['bound']:.4f}")
    for e in section["missed"]:
        lines.append(
            f"    missed: {e['cause']} -> {e['effect']}: score {e['score']:.4f}, "
            f"bound {e['bound']:.4f} +- {e['stderr']:.4f}"
        )
    return "\n".join(lines)
