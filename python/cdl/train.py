"""Training a dynamics model on transitions of an environment (``cdl train``).

One :class:`TrainConfig` holds every setting; :func:`train_dynamics` runs the loop below, which
reads top to bottom:

1. seed torch and numpy from ``config.seed`` (the only place randomness is seeded);
2. build the env, collect its transitions (chemical: random policy; physical: scripted policy)
   or load a dataset, and split it into train / held-out data by episode (10% held out);
3. build the model from the env's variable spec (``METHODS[config.method]``);
4. per update: sample ``H``-step segments, take an Adam step on ``model.loss``; every
   ``eval_every`` updates call ``model.on_eval`` on a held-out batch (CDL: the CMI estimate and
   its moving average); log to TensorBoard and the progress bar (steps/s, losses, graph F1);
   checkpoint every ``checkpoint_minutes``; with ``average_weights_from``, add the weights to
   their running average (Polyak averaging) over the last part of the run;
5. at the end (with averaging: on a copy with the averaged weights, for CDL its CMI
   estimated on all held-out transitions) write the final checkpoint, ``result.json`` and
   ``graph.png``.

Run directory ``DIR`` (``config.out``)::

    DIR/train_config.json      the TrainConfig
    DIR/env_params.npz         the env's exported parameters (chemical CPTs), to rebuild it
    DIR/data/                  the transition dataset (cdl.data format; collected into
                               data.partial/ and renamed when complete)
    DIR/checkpoints/step-N/    model.safetensors + model.json, state.pt (optimizer, RNG states,
                               sampler states, step, wall time, the weights' running average);
                               a finished run that averaged its weights also has
                               final_model.safetensors + .json, the returned model
    DIR/checkpoint             name of the newest complete checkpoint (written last, atomically)
    DIR/tb/                    TensorBoard logs
    DIR/result.json, graph.png

A checkpoint holds everything the loop's future depends on, and it is taken between updates, so
``train_dynamics(config, resume=True)`` continues exactly where the checkpoint left off: an
interrupted and resumed run ends with the same weights and graph as an uninterrupted run with
the same seed and thread count.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from cdl._alloc import keep_freed_memory
from cdl.data import (
    DEFAULT_POLICY,
    DEFAULT_TRANSITIONS,
    SegmentSampler,
    TransitionDataset,
    collect,
    make_env,
)
from cdl.models import METHODS, DynamicsModel
from cdl.models.base import check_config_fields
from cdl.models.cdl import CDL
from cdl.optim import WeightAverage

__all__ = ["TrainConfig", "TrainResult", "load_run", "train", "train_dynamics"]

Callback = Callable[[int, DynamicsModel, dict[str, float]], None]

FAST_SETTINGS: dict[str, Any] = {
    "batch_size": 128,
    "lr": 3e-3,
    "eval_every": 5,
    "eval_batch": 128,
    "lr_schedule": "cosine",
    "model": {"ema_discount": 0.95},
}
"""``cdl train --fast``: for short runs on small instances. Larger batches and learning rate
than the paper's (32, 3e-4) with a cosine decay, and a CMI moving average over ~20 evaluations
of 128 held-out transitions instead of the paper's ~1000 of 32 (which suits 500K updates)."""


@dataclasses.dataclass
class TrainConfig:
    """Every setting of a training run (defaults: the paper's chemical collider run)."""

    env: str = "chemical"
    """``"chemical"`` or ``"physical"``."""
    graph: str = "collider"
    """Chemical object DAG: ``collider``, ``chain``, ``full``, ... (chemical only)."""
    num_objects: int = 10
    """Chemical objects N (chemical only)."""
    num_colors: int = 5
    """Chemical colors C (chemical only)."""
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Further keyword arguments of the env constructor."""
    method: str = "cdl"
    """Model: a key of :data:`cdl.models.METHODS`."""
    model: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides of the method's ``Config`` fields (defaults: ``Config.for_env``)."""
    seed: int = 0
    out: str | None = None
    """Run directory; ``None`` trains in memory without files."""
    num_transitions: int | None = None
    """Transitions to collect (default: the paper's, chemical 100K, physical 2M)."""
    collect_envs: int = 64
    """Envs stepped together during collection."""
    data: str | None = None
    """Train on this dataset directory instead of collecting."""
    heldout_fraction: float = 0.1
    horizon: int = 3
    """Prediction steps H of the multi-step loss."""
    batch_size: int = 32
    lr: float = 3e-4
    lr_schedule: str = "constant"
    """``"constant"`` (the paper's) or ``"cosine"``: decay to 0 at ``steps``, which settles the
    weights (and so the CMI estimates) at the end of short runs."""
    steps: int = 500_000
    """Number of updates."""
    max_minutes: float | None = None
    """Stop after this much training wall time (the run then is not reproducible to the step)."""
    eval_every: int = 10
    """Call ``model.on_eval`` (CDL: CMI) every this many updates."""
    average_weights_from: float | None = None
    """Polyak averaging: keep the uniform average of the weights over the updates after
    ``round(average_weights_from * steps)`` and return the model with the averaged weights;
    for CDL its CMI is then estimated on every held-out transition
    (:meth:`cdl.models.CDL.estimate_cmi`), since the moving average was taken along the raw
    weights. ``None`` (the default, the paper's) keeps the last weights and the moving
    average. Checkpoints hold the raw weights and the running sums, so runs resume exactly
    (a run resumed with another ``steps`` keeps the sums taken so far). A run stopped by
    ``max_minutes`` before the window starts returns its last weights."""
    eval_batch: int = 32
    log_every: int = 100
    checkpoint_minutes: float = 5.0
    checkpoint_every: int | None = None
    """Also checkpoint every this many updates."""
    num_threads: int = 1
    """torch intra-op threads. The heavy part of CDL (the fused feature kernel) runs on the Rust
    thread pool (``RAYON_NUM_THREADS``, default all cores); on a 2-core machine one torch thread
    for the remaining small tensor ops is fastest, as OpenMP threads otherwise contend with it."""
    fused_update: bool = True
    """Let models compute each update in one fused Rust pass where they can (CDL on the chemical
    and physical environments: ``CDL.loss_backward``); ``False`` trains with torch autograd,
    the same loss and gradients up to float rounding, 2-3x slower."""
    progress: bool = True

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field."""
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {sorted(METHODS)}, got {self.method!r}")
        if self.env not in DEFAULT_TRANSITIONS:
            raise ValueError(f"env must be one of {sorted(DEFAULT_TRANSITIONS)}, got {self.env!r}")
        if self.env == "manipulation" and not self.data:
            raise ValueError(
                "env='manipulation' trains on a collected dataset: run `cdl collect manipulation "
                "--transitions N --workers W --out DIR` first and pass data=DIR (--data DIR)"
            )
        positive = ("horizon", "batch_size", "steps", "eval_every", "eval_batch", "log_every")
        for name in (*positive, "collect_envs", "num_threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_transitions is not None and self.num_transitions < 2:
            raise ValueError(f"num_transitions must be >= 2, got {self.num_transitions}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(
                f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}"
            )
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0 < self.heldout_fraction < 1:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {self.heldout_fraction}")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise ValueError(f"max_minutes must be > 0, got {self.max_minutes}")
        if self.checkpoint_minutes <= 0:
            raise ValueError(f"checkpoint_minutes must be > 0, got {self.checkpoint_minutes}")
        if self.average_weights_from is not None and not 0 <= self.average_weights_from < 1:
            raise ValueError(
                f"average_weights_from must be in [0, 1) or None, got {self.average_weights_from}"
            )
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        self.model_config()  # unknown or invalid model fields

    def env_arguments(self) -> dict[str, Any]:
        """Keyword arguments of the env constructor (besides ``num_envs`` and ``seed``)."""
        base: dict[str, Any] = {}
        if self.env == "chemical":
            base = {
                "num_objects": self.num_objects,
                "num_colors": self.num_colors,
                "graph": self.graph,
            }
        return {**base, **self.env_kwargs}

    def model_config(self) -> Any:
        """The method's ``Config``: ``Config.for_env`` with :attr:`model` applied."""
        cls = METHODS[self.method].Config
        check_config_fields(cls, self.model)
        graph = self.graph if self.env == "chemical" else None
        base = cls.for_env(self.env, graph).to_dict()
        cfg = cls.from_dict({**base, **self.model})
        cfg.validate()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        check_config_fields(cls, data)
        return cls(**data)


@dataclasses.dataclass
class TrainResult:
    """What a run produced (also written to ``result.json``)."""

    model: DynamicsModel
    summary: dict[str, Any]


# ---------------------------------------------------------------------------------- helpers
def _atomic_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _env_params(env: Any) -> dict[str, npt.NDArray[Any]] | None:
    export = getattr(env, "export_params", None)
    return dict(export()) if export is not None else None


def _build_env(config: TrainConfig, run_dir: Path | None) -> Any:
    """The env of the run; rebuilt from ``env_params.npz`` when a run directory has one."""
    params_path = run_dir / "env_params.npz" if run_dir is not None else None
    if params_path is not None and params_path.exists():
        from cdl.envs import ChemicalEnv

        with np.load(params_path) as data:
            params = {k: data[k] for k in data.files}
        kwargs = {
            k: v
            for k, v in config.env_arguments().items()
            if k not in ("num_objects", "num_colors", "graph")
        }
        return ChemicalEnv.from_params(
            params, num_envs=config.collect_envs, seed=config.seed, **kwargs
        )
    return make_env(config.env, config.collect_envs, config.seed, **config.env_arguments())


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


def _checkpoint_dir(run_dir: Path) -> Path | None:
    pointer = run_dir / "checkpoint"
    if not pointer.exists():
        return None
    path = run_dir / "checkpoints" / pointer.read_text().strip()
    return path if path.exists() else None


def _save_checkpoint(
    run_dir: Path,
    model: DynamicsModel,
    optimizer: torch.optim.Optimizer,
    samplers: dict[str, SegmentSampler],
    step: int,
    wall_time: float,
    averager: WeightAverage | None = None,
    final_model: DynamicsModel | None = None,
) -> None:
    """Write ``checkpoints/step-N`` completely, then point ``checkpoint`` at it. The model
    there holds the raw weights (what a resumed run continues from); ``final_model``, where
    training ended with averaged weights, goes beside it as ``final_model``."""
    name = f"step-{step:09d}"
    root = run_dir / "checkpoints"
    tmp = root / (name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / "model")
    if final_model is not None:
        final_model.save(tmp / "final_model")
    state = {
        "step": step,
        "wall_time": wall_time,
        "optimizer": optimizer.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "samplers": {k: s.state for k, s in samplers.items()},
    }
    if averager is not None:
        state["weight_average"] = averager.state
    torch.save(state, tmp / "state.pt")
    final = root / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    pointer = run_dir / "checkpoint"
    previous = _checkpoint_dir(run_dir)
    ptmp = run_dir / "checkpoint.tmp"
    ptmp.write_text(name)
    os.replace(ptmp, pointer)
    if previous is not None and previous != final:
        shutil.rmtree(previous, ignore_errors=True)


def load_run(run_dir: str | os.PathLike[str]) -> DynamicsModel:
    """The model of a run directory's newest checkpoint: the returned model of a finished run
    (with averaged weights where the run averaged them), else the weights of the last
    checkpoint."""
    path = _checkpoint_dir(Path(run_dir))
    if path is None:
        raise ValueError(f"{run_dir} has no checkpoint (no 'checkpoint' file)")
    final = path / "final_model"
    if final.with_suffix(".json").exists():
        return DynamicsModel.load(final)
    return DynamicsModel.load(path / "model")


def _versions() -> dict[str, str]:
    import cdl

    return {
        "cdl": cdl.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


# ---------------------------------------------------------------------------------- the loop
def train(
    config: TrainConfig, resume: bool = False, callback: Callback | None = None
) -> TrainResult:
    """Train as described in the module docstring and return the model and the summary.

    With ``resume=True``, ``config.out`` must hold a run; its newest checkpoint is continued
    (``config.steps`` / ``max_minutes`` may differ from the original run; other settings must
    match the stored ones). ``callback(step, model, info)`` runs after every update.
    """
    config.validate()
    run_dir = Path(config.out) if config.out is not None else None
    if resume:
        if run_dir is None:
            raise ValueError("resume=True needs config.out, the run directory")
        stored_path = run_dir / "train_config.json"
        if not stored_path.exists():
            raise ValueError(f"{run_dir} is not a training run: {stored_path} does not exist")
        stored = TrainConfig.from_dict(json.loads(stored_path.read_text()))
        ignore = (
            "steps",
            "max_minutes",
            "progress",
            "out",
            "checkpoint_minutes",
            "checkpoint_every",
        )
        # Compare as JSON (tuples and lists alike), as the stored config was written.
        mine, theirs = (json.loads(json.dumps(c.to_dict())) for c in (config, stored))
        diff = [k for k in mine if k not in ignore and mine[k] != theirs[k]]
        if diff:
            raise ValueError(f"config differs from the stored run {run_dir} in {diff}")

    # 1. Seeding: the one place.
    torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    keep_freed_memory()

    # 2. Environment and data.
    env = _build_env(config, run_dir)
    truth = env.ground_truth_graph() if hasattr(env, "ground_truth_graph") else None
    data_dir = Path(config.data) if config.data else (run_dir / "data" if run_dir else None)
    if data_dir is not None and (data_dir / "spec.json").exists():
        dataset = TransitionDataset.load(data_dir)
    elif config.data:
        raise ValueError(f"data={config.data!r} is not a transition dataset directory")
    else:
        if run_dir is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
            params = _env_params(env)
            if params is not None:
                np.savez(run_dir / "env_params.npz", **params)
        count = config.num_transitions or DEFAULT_TRANSITIONS[config.env]
        # Collect into a side directory, renamed once complete: a crash never leaves a partial
        # dataset where a later run would load it.
        partial = data_dir.with_name(data_dir.name + ".partial") if data_dir else None
        if partial is not None:
            shutil.rmtree(partial, ignore_errors=True)
        dataset = collect(
            env,
            count,
            policy=DEFAULT_POLICY[config.env],
            seed=config.seed,
            out_dir=partial,
            env_name=config.env,
            env_kwargs=config.env_arguments(),
        )
        if partial is not None and data_dir is not None:
            os.replace(partial, data_dir)
    if dataset.spec != env.variables:
        raise ValueError(
            f"the dataset's variables ({len(dataset.spec)}) do not match the env "
            f"{config.env!r} ({len(env.variables)}): wrong data directory or env settings"
        )
    train_data, heldout = dataset.split(config.heldout_fraction, seed=config.seed)
    samplers = {
        "train": SegmentSampler(train_data, config.horizon, seed=config.seed + 1),
        "heldout": SegmentSampler(heldout, 1, seed=config.seed + 2),
    }

    # 3. Model and optimizer.
    model = METHODS[config.method](env.variables, config.model_config())
    if isinstance(model, CDL):
        model.use_fused_step = config.fused_update
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, fused=True)
    weights = list(model.parameters())
    averager = WeightAverage(weights) if config.average_weights_from is not None else None
    average_after = round((config.average_weights_from or 0.0) * config.steps)
    start, wall_time = 0, 0.0
    if resume:
        assert run_dir is not None
        path = _checkpoint_dir(run_dir)
        if path is None:
            raise ValueError(f"{run_dir} has no checkpoint to resume from")
        loaded = DynamicsModel.load(path / "model")
        if loaded.spec != model.spec or type(loaded) is not type(model):
            raise ValueError(f"checkpoint {path} does not match the env or method of the run")
        model.load_state_dict(loaded.state_dict())
        state = torch.load(path / "state.pt", weights_only=False)
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        for key, sampler in samplers.items():
            sampler.state = state["samplers"][key]
        start, wall_time = int(state["step"]), float(state["wall_time"])
        if averager is not None and "weight_average" in state:
            averager.state = state["weight_average"]
    else:
        model.fit_normalization(train_data.obs, train_data.next_obs)
        if run_dir is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
            _atomic_json(run_dir / "train_config.json", config.to_dict())

    writer = None
    if run_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"), purge_step=start)
    from tqdm import tqdm

    bar = tqdm(
        total=config.steps, initial=start, disable=not config.progress, unit="upd", smoothing=0.05
    )

    # 4. The loop.
    step = start
    begin = time.perf_counter() - wall_time
    last_checkpoint = time.perf_counter()
    metrics: dict[str, float] = {}
    model.train()
    while step < config.steps:
        if config.lr_schedule == "cosine":
            for group in optimizer.param_groups:
                group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * step / config.steps))
        obs, actions = samplers["train"].sample(config.batch_size)
        loss, info = model.update(obs, actions, step, optimizer)
        step += 1
        if averager is not None and step > average_after:
            averager.add(weights)

        if step % config.eval_every == 0:
            info.update(
                model.on_eval(*samplers["heldout"].sample_transitions(config.eval_batch), step)
            )
        if step % config.log_every == 0 or step == config.steps:
            info["loss"] = loss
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
            _save_checkpoint(run_dir, model, optimizer, samplers, step, wall_time, averager)
            last_checkpoint = time.perf_counter()
        if callback is not None:
            callback(step, model, info)
        if config.max_minutes is not None and wall_time > 60 * config.max_minutes:
            break
    bar.close()
    model.eval()

    # 5. Final checkpoint and results.
    final = model
    if averager is not None and averager.count > 0:
        final = _averaged_model(model, averager, heldout)
    summary = _summary(config, final, truth, step, wall_time, env)
    if averager is not None and final is not model:
        summary["weight_average"] = {
            "after_update": average_after,
            "updates_averaged": averager.count,
            "last_weights_metrics": _graph_metrics(model, truth),
        }
    if run_dir is not None:
        _save_checkpoint(
            run_dir,
            model,
            optimizer,
            samplers,
            step,
            wall_time,
            averager,
            final if final is not model else None,
        )
        _atomic_json(run_dir / "result.json", summary)
        scores = final.graph_scores()
        if scores is not None and final.threshold is not None:
            from matplotlib import pyplot as plt

            from cdl.plots import graph_heatmap

            fig = graph_heatmap(
                scores,
                truth,
                threshold=final.threshold,
                names=list(final.spec.names),
                title=f"{config.method} on {_env_label(config)} (seed {config.seed})",
                path=run_dir / "graph.png",
            )
            plt.close(fig)
    if writer is not None:
        writer.close()
    return TrainResult(final, summary)


def _averaged_model(
    model: DynamicsModel, averager: WeightAverage, heldout: TransitionDataset
) -> DynamicsModel:
    """A copy of ``model`` with the averaged weights; a CDL copy gets its CMI estimated on all
    of ``heldout``."""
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


def _env_label(config: TrainConfig) -> str:
    if config.env == "chemical":
        return f"chemical {config.graph}{config.num_objects}"
    return config.env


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
        "method": config.method,
        "env": _env_label(config),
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


# ---------------------------------------------------------------------------------- CLI
def _key_values(items: list[str] | None, flag: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"{flag} expects KEY=VALUE, got {item!r}")
        try:
            out[key.replace("-", "_")] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.replace("-", "_")] = raw
    return out


def config_from_args(args: Any) -> tuple[TrainConfig, bool]:
    """The :class:`TrainConfig` of parsed ``cdl train`` arguments, and whether to resume."""
    if args.resume:
        stored = Path(args.resume) / "train_config.json"
        if not stored.exists():
            raise SystemExit(f"--resume {args.resume}: no train_config.json there")
        config = TrainConfig.from_dict(json.loads(stored.read_text()))
        config.out = str(args.resume)
        if args.steps is not None:
            config.steps = args.steps
        if args.max_minutes is not None:
            config.max_minutes = args.max_minutes
        config.progress = not args.no_progress
        return config, True
    model = dict(FAST_SETTINGS["model"]) if args.fast else {}
    model.update(_key_values(args.model_arg, "--model-arg"))
    for flag, key in (("threshold", "threshold"), ("ema_discount", "ema_discount")):
        if getattr(args, flag) is not None:
            model[key] = getattr(args, flag)
    fields: dict[str, Any] = {k: v for k, v in FAST_SETTINGS.items() if k != "model"}
    if not args.fast:
        fields = {}
    for key in (
        "steps",
        "num_transitions",
        "data",
        "horizon",
        "batch_size",
        "lr",
        "lr_schedule",
        "eval_every",
        "eval_batch",
        "average_weights_from",
        "checkpoint_minutes",
        "max_minutes",
    ):
        if getattr(args, key) is not None:
            fields[key] = getattr(args, key)
    config = TrainConfig(
        env=args.env,
        graph=args.graph,
        num_objects=args.num_objects,
        num_colors=args.num_colors,
        env_kwargs=_key_values(args.env_arg, "--env-arg"),
        method=args.method,
        model=model,
        seed=args.seed,
        num_threads=args.threads,
        fused_update=not args.autograd,
        progress=not args.no_progress,
        **fields,
    )
    label = f"{args.env}-{args.graph}{args.num_objects}" if args.env == "chemical" else args.env
    config.out = args.out or str(Path("runs") / f"{label}-{args.method}-seed{args.seed}")
    if (Path(config.out) / "train_config.json").exists():
        raise SystemExit(
            f"{config.out} already holds a run: continue it with --resume {config.out}, "
            "or choose another --out"
        )
    return config, False


def main(args: Any) -> int:
    """``cdl train``: train, then print the learned graph, its partition and its metrics."""
    from cdl.cli import _format_graph

    config, resume = config_from_args(args)
    try:
        result = train(config, resume=resume)
    except ValueError as exc:
        raise SystemExit(f"cdl train: {exc}") from exc
    s = result.summary
    names = s["variables"]
    print(
        f"\n{s['env']}, {s['method']}, seed {s['seed']}: {s['steps']} updates in "
        f"{s['wall_time_s']:.0f} s"
    )
    if s["graph"] is not None:
        from cdl import graph as cgraph

        g = np.array(s["graph"], dtype=bool)
        print(f"learned causal graph (CMI >= {s['threshold']}; rows = effect, columns = cause):")
        print(_format_graph(g, names))
        print(cgraph.partition(g).describe(names))
        kept = s["abstraction"]
        print(f"      abstraction: phi(s) = ({', '.join(names[i] for i in kept)})")
    m = s["metrics"]
    if m:
        exact = "exact" if m["accuracy"] == 1.0 else "not exact"
        print(
            f"vs ground truth: accuracy {m['accuracy']:.4f}, precision {m['precision']:.3f}, "
            f"recall {m['recall']:.3f}, F1 {m['f1']:.3f} ({exact}; diagonal excluded)"
        )
        if "best_accuracy" in m:
            print(
                f"  at the best-F1 threshold {m['best_threshold']:.4g} (the paper's evaluation, "
                f"App. D.2.1): accuracy {m['best_accuracy']:.4f}, F1 {m['best_f1']:.3f}; "
                f"ROC AUC {m['roc_auc']:.3f}"
            )
    if config.out:
        print(
            f"results: {config.out}/result.json, {config.out}/graph.png, TensorBoard logs in "
            f"{config.out}/tb"
        )
    return 0


# ---------------------------------------------------------------------------------- benchmark
RELEASE_UPDATES_PER_S = 3.1
"""The authors' release on chemical collider10, this kind of 2-core machine (batch 64, [64, 64]
extractors, H = 2, one env step and the periodic CMI evaluation per update)."""


_BenchMode = Literal["update", "torch_adam", "pass_only"]


def _updates_per_second(
    model: DynamicsModel,
    opt: torch.optim.Optimizer,
    train_s: SegmentSampler,
    held_s: SegmentSampler,
    batch: int,
    count: int,
    eval_every: int = 10,
    eval_batch: int = 32,
    mode: _BenchMode = "update",
) -> tuple[float, float]:
    """Updates per wall-clock second and per CPU-second (all threads of the process). ``mode``
    ``"update"`` is :meth:`model.update`; ``"torch_adam"`` takes torch's own ``opt.step()``
    instead of its step; ``"pass_only"`` runs the fused pass alone, its gradients returned and
    no step taken (what the Adam step adds to an update, not a training update)."""

    def update(step: int) -> None:
        obs, actions = train_s.sample(batch)
        if mode == "torch_adam":
            opt.zero_grad(set_to_none=True)
            model.loss_backward(obs, actions, step)
            opt.step()
        elif mode == "pass_only":
            assert isinstance(model, CDL)
            model._fused_gradients(obs, actions, step)
        else:
            model.update(obs, actions, step, opt)
        if step % eval_every == 0:
            model.on_eval(*held_s.sample_transitions(eval_batch), step)

    for step in range(5):
        update(step)
    start, cpu = time.perf_counter(), time.process_time()
    for step in range(count):
        update(step)
    return count / (time.perf_counter() - start), count / (time.process_time() - cpu)


def bench_updates(updates: int = 200, num_objects: int = 10) -> list[dict[str, Any]]:
    """Training updates per second of CDL on chemical collider (``cdl bench train``).

    Each timed update is one segment batch, one Adam step and, every 10th update, the CMI
    evaluation on 32 held-out transitions, as in training (every 5th on 128 for ``--fast``).
    Returns one row per setting. The first row runs the paper's setting with glibc's default
    allocator settings, before :func:`cdl._alloc.keep_freed_memory` is applied for the rest
    (as training applies it), where this process has not applied it already.
    """
    from cdl import _alloc

    torch.set_num_threads(1)
    env = make_env("chemical", 16, 0, num_objects=num_objects, graph="collider")
    data = collect(env, 5000, seed=0)
    train_data, heldout = data.split(0.1)
    paper = "paper: linear extractors, d_f 64, q [64, 32]"
    autograd = "paper sizes, torch autograd (no fused step)"
    torch_adam = "paper sizes, fused step, torch's Adam (1 thread)"
    pass_only = "paper sizes, fused pass only (no Adam step)"
    # (name, model overrides, batch, H, CMI every, CMI batch)
    settings: list[tuple[str, dict[str, Any], int, int, int, int]] = [
        (autograd, {}, 32, 3, 10, 32),
        (paper, {}, 32, 3, 10, 32),
        (torch_adam, {}, 32, 3, 10, 32),
        (pass_only, {}, 32, 3, 10, 32),
        ("paper sizes, release batch 64, H 2", {}, 64, 2, 10, 32),
        ("paper sizes, --fast (CMI on 128 every 5)", {}, 128, 3, 5, 128),
        ("release: [64, 64] extractors", {"extractor_hidden": (64, 64)}, 64, 2, 10, 32),
    ]
    untuned = "paper sizes, autograd, glibc's default malloc"
    if not _alloc.keep_freed_memory_called():
        settings.insert(0, (untuned, {}, 32, 3, 10, 32))
    rows = []
    for name, overrides, batch, horizon, eval_every, eval_batch in settings:
        if name != untuned:
            _alloc.keep_freed_memory()
        torch.manual_seed(0)
        config = dataclasses.replace(CDL.Config.for_env("chemical", "collider"), **overrides)
        model = CDL(env.variables, config)
        model.use_fused_step = name not in (untuned, autograd)
        opt = torch.optim.Adam(model.parameters(), lr=3e-4, fused=True)
        train_s = SegmentSampler(train_data, horizon, seed=1)
        held_s = SegmentSampler(heldout, 1, seed=2)

        slow = overrides or not model.use_fused_step
        count = updates if not slow else max(20, updates // 5)
        modes: dict[str, _BenchMode] = {torch_adam: "torch_adam", pass_only: "pass_only"}
        mode = modes.get(name, "update")
        per_s, per_cpu_s = _updates_per_second(
            model, opt, train_s, held_s, batch, count, eval_every, eval_batch, mode
        )
        rows.append(
            {
                "setting": name,
                "autograd_baseline": name == autograd,
                "batch": batch,
                "horizon": horizon,
                "updates_per_s": per_s,
                "samples_per_s": per_s * batch,
                "vs_release": per_s / RELEASE_UPDATES_PER_S,
                "updates_per_cpu_s": per_cpu_s,
            }
        )
    return rows
