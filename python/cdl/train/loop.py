"""The training loop of ``cdl train``: :func:`train` a dynamics model on an environment's
transitions.

One :class:`TrainConfig` holds every setting; :func:`train_dynamics` runs the loop below, which
reads top to bottom:

1. seed torch and numpy from ``config.seed`` (the only place randomness is seeded);
2. build the env, collect its transitions with the env's default policy (chemical: random;
   physical: scripted; :attr:`cdl.envs.EnvFamily.default_policy`) or load a dataset, and
   split it into train / held-out data by episode (10% held out);
3. build the model from the env's variable spec (``METHODS[config.method]``) on
   ``config.device``, where every sampled batch is moved too (the fused Rust passes run on the
   CPU only: a cuda model trains with autograd); what follows the loop (the returned model, the
   summary, saved weights and checkpoints) is on the CPU;
4. per update: sample ``H``-step segments, take an Adam step on ``model.loss``; every
   ``eval_every`` updates call ``model.on_eval`` on a held-out batch (CDL: the CMI estimate and
   its moving average); log to TensorBoard and the progress bar (steps/s, losses, graph F1);
   checkpoint every ``checkpoint_minutes``; with ``average_weights_from``, add the weights to
   their running average (Polyak averaging) over the last part of the run;
5. at the end write the final checkpoint of the trained weights; then (with averaging: on a
   copy with the averaged weights, for CDL its CMI estimated on all held-out transitions,
   stored in the final checkpoint too) ``result.json`` and ``graph.png``. Without a ground
   truth (``env="data"``) ``result.json`` reports the held-out log-likelihood of each variable
   and, for CDL, each edge's bootstrap confidence (:mod:`cdl.eval.stability`) instead of
   graph accuracy.

Run directory ``DIR`` (``config.out``), locked for the run's life (``DIR/.lock``, one writer)::

    DIR/train_config.json      the TrainConfig (written first)
    DIR/env_params.npz         the env's exported parameters (chemical CPTs), to rebuild it
    DIR/run.json               the run's identity: digests of the config and of env_params.npz
    DIR/data/                  the transition dataset (cdl.data format; collected into
                               data.partial/ and renamed when complete; carries the identity)
    DIR/checkpoints/step-N/    model.safetensors + model.json, state.pt (optimizer, RNG states,
                               sampler states, step, wall time, the weights' running average,
                               the identity); a finished run that averaged its weights also has
                               final_model.safetensors + .json, the returned model
    DIR/checkpoint             name of the newest complete checkpoint (written last, atomically)
    DIR/tb/                    TensorBoard logs
    DIR/result.json, graph.png (written after the final checkpoint; result.json carries the
                               identity)

A checkpoint holds everything the loop's future depends on, and it is taken between updates, so
``train_dynamics(config, resume=True)`` continues exactly where the checkpoint left off: an
interrupted and resumed run ends with the same weights and graph as an uninterrupted run with
the same seed and thread count. A run interrupted before its first checkpoint resumes from step
0 on its dataset (collected again if collection had not finished), which is the same run.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cdl._alloc import keep_freed_memory
from cdl._io import DirLock, atomic_json
from cdl._progress import progress
from cdl.data import SegmentSampler, TransitionDataset
from cdl.data.mapped import MappedSegmentSampler, MappedSplit
from cdl.models import METHODS, DynamicsModel
from cdl.models.cdl import CDL
from cdl.optim import WeightAverage
from cdl.train.checkpoint import restore, save_checkpoint
from cdl.train.config import TrainConfig
from cdl.train.run_dir import Identity, build_env, load_or_collect, prepare

__all__ = ["Callback", "TrainResult", "train", "train_dynamics"]

Callback = Callable[[int, DynamicsModel, dict[str, float]], None]


@dataclasses.dataclass
class TrainResult:
    """What a run produced (also written to ``result.json``)."""

    model: DynamicsModel
    summary: dict[str, Any]


def _score_metrics(
    model: DynamicsModel, truth: npt.NDArray[np.bool_] | None
) -> dict[str, float] | None:
    """:func:`cdl.eval.metrics.score_metrics` of the model's scores, where it has scores and the
    env a ground truth."""
    from cdl.eval.metrics import score_metrics

    scores, threshold = model.graph_scores(), model.threshold
    if scores is None or truth is None or threshold is None or scores.shape != truth.shape:
        return None
    return {k: float(v) for k, v in score_metrics(scores, truth, threshold).items()}


def _graph_metrics(
    model: DynamicsModel,
    truth: npt.NDArray[np.bool_] | None,
    scored: dict[str, float] | None = None,
) -> dict[str, float]:
    """The current graph's accuracy, precision, recall and F1 at the model's threshold and, from
    its scores (``scored``: :func:`_score_metrics`, computed here if not given), ROC AUC and the
    accuracy and F1 at the best-F1 threshold: the paper's evaluation (App. D.2.1), which
    searches the threshold after training."""
    from cdl.eval.metrics import graph_metrics

    graph = model.causal_graph()
    if graph is None or truth is None or graph.shape != truth.shape:
        return {}
    m = graph_metrics(graph, truth)
    out = {k: float(m[k]) for k in ("accuracy", "precision", "recall", "f1")}
    if scored is None:
        scored = _score_metrics(model, truth)
    if scored is not None:
        keys = ("roc_auc", "best_threshold", "best_accuracy", "best_f1")
        out.update({k: scored[k] for k in keys})
    return out


RESULT_SCHEMA_VERSION = 1
"""Version of the layout of ``result.json``."""
GRAPH_CONVENTION = (
    "graphs and score matrices are (d, d + 1): row = effect s_j(t+1), column = cause s_i(t), "
    "last column = the action a(t)"
)


def _commit() -> str | None:
    """The git commit of the package's source tree, where it is a checkout (else ``None``)."""
    import subprocess

    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def _versions() -> dict[str, str | None]:
    import cdl

    return {
        "commit": _commit(),
        "cdl": cdl.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def train(
    config: TrainConfig,
    resume: bool = False,
    callback: Callback | None = None,
    *,
    overwrite: bool = False,
) -> TrainResult:
    """Train as described in the module docstring and return the model and the summary.

    With ``resume=True``, ``config.out`` must hold a run; it continues from its newest
    checkpoint, or from step 0 on its dataset (collected first if collection had not finished)
    when it has none yet (``config.steps`` / ``max_minutes`` may differ from the original run;
    other settings must match the stored ones). Without it, a ``config.out`` that holds a run
    of another config is refused unless ``overwrite``; a run of the same config starts again
    from step 0 (see :mod:`cdl.train.run_dir`). The run directory is locked for the whole run
    (:class:`cdl._io.DirLock`): a second process gets an error naming the holder's PID.
    ``callback(step, model, info)`` runs after every update.
    """
    config.validate()
    if config.out is None:
        if resume or overwrite:
            raise ValueError("resume and overwrite need config.out, the run directory")
        return _train(config, None, False, False, callback)
    run_dir = Path(config.out)
    if resume and not (run_dir / "train_config.json").exists():
        raise ValueError(
            f"{run_dir} is not a training run: {run_dir / 'train_config.json'} does not exist"
        )
    with DirLock(run_dir, "run directory"):
        return _train(config, run_dir, resume, overwrite, callback)


def _train(
    config: TrainConfig,
    run_dir: Path | None,
    resume: bool,
    overwrite: bool,
    callback: Callback | None,
) -> TrainResult:
    # 1. Seeding: the one place.
    torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    keep_freed_memory()

    # 2. Run directory (its identity first), environment and data.
    ident: Identity | None = None
    if run_dir is not None:
        env, ident = prepare(config, run_dir, resume, overwrite)
    else:
        env = build_env(config, None)
    truth = env.ground_truth_graph() if hasattr(env, "ground_truth_graph") else None
    dataset = load_or_collect(config, env, run_dir, ident)
    if dataset.spec != env.variables:
        raise ValueError(
            f"the dataset's variables ({len(dataset.spec)}) do not match the env "
            f"{config.env!r} ({len(env.variables)}): wrong data directory or env settings"
        )
    train_data, heldout = dataset.split(config.heldout_fraction, seed=config.seed)
    samplers: dict[str, SegmentSampler | MappedSegmentSampler] = {
        "train": _train_sampler(train_data, config.horizon, config.seed + 1),
        "heldout": SegmentSampler(heldout, 1, seed=config.seed + 2),
    }

    # 3. Model and optimizer, on the device (the optimizer's state follows the parameters).
    device = torch.device(config.device)
    model = METHODS[config.method](env.variables, config.model_config()).to(device)
    if isinstance(model, CDL):
        model.use_fused_step = config.fused_update
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, fused=True)
    weights = list(model.parameters())
    averager = WeightAverage(weights) if config.average_weights_from is not None else None
    average_after = round((config.average_weights_from or 0.0) * config.steps)
    start, wall_time = 0, 0.0
    restored = None
    if resume:
        assert run_dir is not None
        restored = restore(run_dir, model, optimizer, samplers, averager, ident)
    if restored is not None:
        start, wall_time = restored.step, restored.wall_time
    else:  # a new run, or one resumed before its first checkpoint: step 0
        model.fit_normalization(*_normalization_data(train_data, config.seed))

    writer = None
    if run_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"), purge_step=start)
    bar = progress(
        config.steps,
        initial=start,
        enabled=config.progress,
        unit="upd",
        smoothing=0.05,
        desc="train",
    )

    # 4. The loop.
    step = start
    begin = time.perf_counter() - wall_time
    last_checkpoint = time.perf_counter()
    last_saved = start if restored is not None else -1
    metrics: dict[str, float] = {}
    last_loss = float("nan")
    model.train()
    while step < config.steps:
        if config.lr_schedule == "cosine":
            for group in optimizer.param_groups:
                group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * step / config.steps))
        obs, actions = _to(device, *samplers["train"].sample(config.batch_size))
        loss, info = model.update(obs, actions, step, optimizer)
        last_loss = float(loss)
        step += 1
        if averager is not None and step > average_after:
            averager.add(weights)

        if step % config.eval_every == 0:
            held = samplers["heldout"].sample_transitions(config.eval_batch)
            held_obs, held_action, held_next = _to(device, *held)
            info.update(model.on_eval(held_obs, held_action, held_next, step))
        if step % config.log_every == 0 or step == config.steps:
            info["loss"] = loss
            info["lr"] = float(optimizer.param_groups[0]["lr"])
            metrics = _graph_metrics(model, truth)
            if writer is not None:
                for key, value in {**info, **metrics}.items():
                    writer.add_scalar(f"train/{key}", value, step)
            shown = {"loss": f"{info['loss']:.3g}"}
            if "f1" in metrics:
                shown["f1"] = f"{metrics['f1']:.3f}"
            bar.set_postfix(shown, refresh=False)
        bar.update(1)
        wall_time = time.perf_counter() - begin
        if run_dir is not None and (
            time.perf_counter() - last_checkpoint > 60 * config.checkpoint_minutes
            or (config.checkpoint_every and step % config.checkpoint_every == 0)
        ):
            save_checkpoint(
                run_dir, model, optimizer, samplers, step, wall_time, averager, identity=ident
            )
            last_checkpoint = time.perf_counter()
            last_saved = step
        if callback is not None:
            callback(step, model, info)
        if config.max_minutes is not None and wall_time > 60 * config.max_minutes:
            break
    bar.close()
    model.eval()

    # 5. Final checkpoint, then the results: the trained weights are on disk before anything
    # after training can fail, and result.json is written only after the final checkpoint.
    # What follows works on the CPU: the returned model is a CPU model whatever the device
    # (the averaged one is built there; the trained one moves there after its checkpoints).
    if run_dir is not None and last_saved != step:
        save_checkpoint(
            run_dir, model, optimizer, samplers, step, wall_time, averager, identity=ident
        )
    final = model
    if averager is not None and averager.count > 0:
        final = _averaged_model(model, averager, heldout)
        if run_dir is not None:
            save_checkpoint(
                run_dir, model, optimizer, samplers, step, wall_time, averager, final, ident
            )
    if device.type != "cpu":
        model.cpu()
    summary = _summary(config, final, truth, step, wall_time, env)
    summary["num_transitions"] = len(dataset)
    if truth is None:  # no ground truth: what the held-out data say instead
        from cdl.eval.stability import edge_confidence, heldout_log_likelihood

        summary["heldout_log_likelihood"] = heldout_log_likelihood(final, heldout)
        confidence = edge_confidence(final, heldout, seed=config.seed)
        summary["edge_confidence"] = confidence.tolist() if confidence is not None else None
    if averager is not None and final is not model:
        summary["weight_average"] = {
            "after_update": average_after,
            "updates_averaged": averager.count,
            "last_weights_metrics": _graph_metrics(model, truth),
        }
    if run_dir is not None:
        summary["run"] = ident
        atomic_json(run_dir / "result.json", summary)
        scores = final.graph_scores()
        if scores is not None and final.threshold is not None:
            from matplotlib import pyplot as plt

            from cdl.plots import graph_heatmap

            fig = graph_heatmap(
                scores,
                truth,
                threshold=final.threshold,
                names=list(final.spec.names),
                title=f"{config.method} on {config.label()} (seed {config.seed})",
                path=run_dir / "graph.png",
            )
            plt.close(fig)
    if writer is not None:
        _log_hparams(writer, config, final, summary, {"loss": last_loss})
        writer.close()
    return TrainResult(final, summary)


def _log_hparams(
    writer: Any,
    config: TrainConfig,
    model: DynamicsModel,
    summary: dict[str, Any],
    last: dict[str, float],
) -> None:
    """The run's settings and final numbers to TensorBoard's HPARAMS tab (``DIR/tb/hparams``):
    every scalar field of the config and of the model's config, against the graph metrics."""

    def scalar(value: Any) -> Any:
        if isinstance(value, (bool, int, float, str)):
            return value
        return str(value)

    hparams = {k: scalar(v) for k, v in config.to_dict().items() if k not in ("out", "model")}
    hparams.update({f"model.{k}": scalar(v) for k, v in model.config.to_dict().items()})
    numbers = {f"hparam/{k}": float(v) for k, v in summary.get("metrics", {}).items()}
    numbers.setdefault("hparam/loss", float(last.get("loss", float("nan"))))
    if "heldout_log_likelihood" in summary:
        numbers["hparam/heldout_log_likelihood"] = float(summary["heldout_log_likelihood"]["total"])
    writer.add_hparams(hparams, numbers, run_name="hparams", global_step=int(summary["steps"]))


def _to(device: torch.device, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``tensors`` on ``device`` (the same tensors on the CPU, no copy)."""
    return tuple(t.to(device) for t in tensors)


def _train_sampler(
    train_data: Any, horizon: int, seed: int
) -> SegmentSampler | MappedSegmentSampler:
    """The training segments' sampler: over the arrays, or the memory maps of a packed
    dataset (:mod:`cdl.data.mapped`)."""
    if isinstance(train_data, MappedSplit):
        return MappedSegmentSampler(train_data, horizon, seed=seed)
    return SegmentSampler(train_data, horizon, seed=seed)


def _normalization_data(train_data: Any, seed: int) -> tuple[Any, Any]:
    """``(obs, next_obs)`` the model's standardisation is fitted on: every training transition,
    or for a packed dataset at most :data:`cdl.data.mapped.NORMALIZATION_ROWS` of them."""
    if isinstance(train_data, MappedSplit):
        return train_data.normalization_sample(seed)
    return train_data.obs, train_data.next_obs


def _averaged_model(
    model: DynamicsModel, averager: WeightAverage, heldout: TransitionDataset
) -> DynamicsModel:
    """A copy of ``model`` with the averaged weights, on the CPU (whatever ``model``'s device);
    a CDL copy gets its CMI estimated on all of ``heldout``."""
    final = type(model)(model.spec, model.config)
    final.load_state_dict(model.state_dict())
    with torch.no_grad():
        for p, mean in zip(final.parameters(), averager.average(), strict=True):
            p.copy_(mean)
    if isinstance(model, CDL) and isinstance(final, CDL):
        final.use_fused_step = model.use_fused_step
        final.estimate_cmi(
            torch.from_numpy(heldout.obs),
            torch.from_numpy(heldout.action),
            torch.from_numpy(heldout.next_obs),
        )
    final.eval()
    return final


def _summary(
    config: TrainConfig,
    model: DynamicsModel,
    truth: npt.NDArray[np.bool_] | None,
    step: int,
    wall_time: float,
    env: Any,
) -> dict[str, Any]:
    from cdl import graph as cgraph

    scores = model.graph_scores()
    learned = model.causal_graph()
    summary: dict[str, Any] = {
        "schema_version": RESULT_SCHEMA_VERSION,
        "graph_convention": GRAPH_CONVENTION,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "method": config.method,
        "env": config.label(),
        "seed": config.seed,
        "steps": step,
        "wall_time_s": round(wall_time, 3),
        "threshold": model.threshold,
        "variables": list(model.spec.names),
        "scores": scores.tolist() if scores is not None else None,
        "graph": learned.tolist() if learned is not None else None,
        "ground_truth": truth.tolist() if truth is not None else None,
        "config": config.to_dict(),
        "model_config": model.config.to_dict(),
        "versions": _versions(),
    }
    if learned is not None:
        summary["partition"] = cgraph.partition(learned).to_dict()
        summary["abstraction"] = cgraph.abstraction(learned).kept.tolist()
    if truth is not None:
        summary["true_partition"] = cgraph.partition(truth).to_dict()
    scored = _score_metrics(model, truth)
    summary["metrics"] = _graph_metrics(model, truth, scored)
    if scored is not None:
        summary["score_metrics"] = scored
    return summary


def train_dynamics(config: TrainConfig, resume: bool = False) -> DynamicsModel:
    """Train a dynamics model (see :func:`train`) and return it."""
    return train(config, resume=resume).model
