"""The settings of a training run: :class:`TrainConfig` (one dataclass; ``cdl train``'s flags are
generated from its fields and their docs) and :data:`FAST_SETTINGS` (``--fast``)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import types
import typing
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cdl._config_fields import check_fields

__all__ = [
    "FAST_SETTINGS",
    "RESUMABLE",
    "TrainConfig",
    "check_dataclass",
    "check_device",
    "fast_settings",
]

FAST_SETTINGS: dict[str, Any] = {
    "batch_size": 128,
    "lr": 3e-3,
    "eval_every": 5,
    "eval_batch": 128,
    "lr_schedule": "cosine",
    "model": {"ema_discount": 0.95},
}
"""``cdl train --fast`` (and the short budgets of ``cdl reproduce``): for short runs on small
instances. Larger batches and learning rate than the paper's (32, 3e-4) with a cosine decay, and
a CMI moving average over ~20 evaluations of 128 held-out transitions instead of the paper's
~1000 of 32 (which suits 500K updates). ``model`` holds settings of the model's ``Config``:
:func:`fast_settings` keeps those the method's ``Config`` has (CDL: ``ema_discount``; the
baselines have no CMI moving average, so only the training part applies to them)."""


def fast_settings(method: str) -> dict[str, Any]:
    """:data:`FAST_SETTINGS` for ``method``: the ``model`` part restricted to the fields of
    the method's ``Config`` (each method declares, through its ``Config``'s fields, which
    short-run model settings apply to it)."""
    from cdl.models import METHODS

    if method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    fields = {f.name for f in dataclasses.fields(METHODS[method].Config)}
    settings = {k: v for k, v in FAST_SETTINGS.items() if k != "model"}
    settings["model"] = {k: v for k, v in FAST_SETTINGS["model"].items() if k in fields}
    return settings


MAX_SEED = 2**32 - 1
"""Largest ``seed``: the env's per-environment seeds are ``seed + i`` (env ``i`` of the
``collect_envs``), the samplers' ``seed + 1`` and ``seed + 2``, all far from wrapping at 64 bits."""

MAX_THREADS = 1024
"""Largest ``num_threads`` (torch intra-op threads)."""

MAX_ENVS = 2**24
"""Largest ``collect_envs``."""


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value: Any) -> bool:
    return _is_int(value) or isinstance(value, (float, np.floating))


def check_value(owner: str, name: str, value: Any, annotation: Any) -> None:
    """``TypeError`` naming ``owner.name`` unless ``value`` fits ``annotation`` (int, float,
    str, bool, ``X | None``, ``Literal``, ``tuple[int, ...]``, ``dict``, ``list``); floats must
    be finite. Other annotations are not checked."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(annotation)
        if value is None and type(None) in args:
            return
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            check_value(owner, name, value, rest[0])
        return
    if origin is typing.Literal:
        if value not in typing.get_args(annotation):
            raise ValueError(
                f"{owner}.{name} must be one of {list(typing.get_args(annotation))}, got {value!r}"
            )
        return
    where = f"{owner}.{name}"
    if annotation is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{where} must be True or False, got {type(value).__name__} {value!r}")
    elif annotation is int:
        if not _is_int(value):
            raise TypeError(f"{where} must be an int, got {type(value).__name__} {value!r}")
    elif annotation is float:
        if not _is_number(value):
            raise TypeError(f"{where} must be a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(float(value)):
            raise ValueError(f"{where} must be a finite number, got {value}")
    elif annotation is str:
        if not isinstance(value, str):
            raise TypeError(f"{where} must be a string, got {type(value).__name__} {value!r}")
    elif origin in (tuple, list):
        if not isinstance(value, (tuple, list)):
            raise TypeError(f"{where} must be a sequence, got {type(value).__name__} {value!r}")
        args = typing.get_args(annotation)
        inner = args[0] if args else None
        if inner in (int, float, str, bool):
            for i, item in enumerate(value):
                check_value(owner, f"{name}[{i}]", item, inner)
    elif origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise TypeError(f"{where} must be a dict, got {type(value).__name__} {value!r}")


def check_dataclass(obj: Any, only: Any = None) -> None:
    """:func:`check_value` of every field of dataclass instance ``obj`` (or of the names in
    ``only``)."""
    cls = type(obj)
    hints = typing.get_type_hints(cls)
    names = set(only) if only is not None else None
    for f in dataclasses.fields(cls):
        if names is None or f.name in names:
            check_value(cls.__name__, f.name, getattr(obj, f.name), hints[f.name])


RESUMABLE = (
    "steps",
    "max_minutes",
    "progress",
    "out",
    "checkpoint_minutes",
    "checkpoint_every",
    "device",
)
"""The fields a resumed run may change; every other one must equal the stored run's (a
checkpoint written on one ``device`` resumes on another)."""

_DEVICE = re.compile(r"cpu|cuda(:\d+)?")
"""The accepted ``device`` values."""


def check_device(device: str) -> None:
    """``ValueError`` naming ``device`` unless it is ``"cpu"``, ``"cuda"`` or ``"cuda:N"`` and,
    for a cuda device, torch sees a cuda device of that index."""
    if not isinstance(device, str) or not _DEVICE.fullmatch(device):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if device == "cpu":
        return
    import torch

    if not torch.cuda.is_available():
        raise ValueError(
            f"device {device!r} needs a CUDA GPU, but torch.cuda.is_available() is False on "
            "this machine (a CPU-only torch build or no visible GPU): use device 'cpu'"
        )
    count = torch.cuda.device_count()
    if ":" in device and int(device.partition(":")[2]) >= count:
        raise ValueError(f"device {device!r}: torch sees {count} CUDA device(s) on this machine")


def _flag(name: str, **extra: Any) -> dict[str, Any]:
    """Field metadata: the command-line flag of a field whose flag is not ``--field-name``."""
    return {"flag": name, **extra}


@dataclasses.dataclass
class TrainConfig:
    """Every setting of a training run (defaults: the paper's chemical collider run)."""

    env: str = "chemical"
    """Environment family: chemical, physical, manipulation, or one registered with
    ``cdl.envs.register_family``."""
    graph: str = "collider"
    """Chemical object DAG: collider, chain, full, ... (chemical only)."""
    num_objects: int = 10
    """Chemical objects N (chemical only)."""
    num_colors: int = 5
    """Chemical colors C (chemical only)."""
    env_kwargs: dict[str, Any] = dataclasses.field(
        default_factory=dict, metadata=_flag("--env-arg")
    )
    """Further keyword arguments of the env constructor."""
    method: str = "cdl"
    """Model: cdl, or a baseline: reg, modular, gnn, mlp (a key of ``cdl.models.METHODS``)."""
    model: dict[str, Any] = dataclasses.field(default_factory=dict, metadata=_flag("--model-arg"))
    """Overrides of the method's ``Config`` fields (defaults: the env's, ``Config.for_env``)."""
    seed: int = 0
    """Seeds the env, the data, the model and training, in ``[0, 2**32 - 1]``: env ``i`` of the
    ``collect_envs`` starts from ``seed + i``, the train / held-out samplers from ``seed + 1`` /
    ``seed + 2``, torch and the split from ``seed``."""
    out: str | None = None
    """Run directory; None trains in memory without files (the CLI's default:
    runs/ENV-METHOD-seedS)."""
    num_transitions: int | None = None
    """Transitions to collect (default: the env's, the paper's dataset size: chemical 100K,
    physical 2M)."""
    collect_envs: int = 64
    """Envs stepped together during collection."""
    data: str | None = None
    """Train on this data instead of collecting: a dataset directory, or (with ``env="data"``,
    a user's own system) an ``.npz``, ``.csv``, ``.parquet`` or ``.feather`` file
    (:func:`cdl.data.read_transitions`)."""
    variables: str | None = None
    """JSON description of the variables of ``data``
    (:meth:`cdl.spec.VariableSpec.from_description`; needed for an array or table file; the CLI
    sets ``env="data"`` when it is given)."""
    heldout_fraction: float = 0.1
    """Fraction of the episodes held out for the CMI estimates and evaluation."""
    horizon: int = 3
    """Prediction steps H of the multi-step loss."""
    batch_size: int = 32
    """Segments per update."""
    lr: float = 3e-4
    """Adam learning rate."""
    lr_schedule: Literal["constant", "cosine"] = "constant"
    """constant (the paper's) or cosine: decay to 0 at ``steps``, which settles the weights (and
    so the CMI estimates) at the end of short runs."""
    steps: int = 500_000
    """Number of updates (the paper's: 500K)."""
    max_minutes: float | None = None
    """Stop after this much training wall time (the run then is not reproducible to the step)."""
    eval_every: int = 10
    """Call ``model.on_eval`` (CDL: CMI) every this many updates."""
    average_weights_from: float | None = None
    """Polyak averaging: keep the uniform average of the weights over the updates after
    ``round(average_weights_from * steps)`` and return the model with the averaged weights;
    for CDL its CMI is then estimated on every held-out transition
    (:meth:`cdl.models.CDL.estimate_cmi`), since the moving average was taken along the raw
    weights. None (the default, the paper's) keeps the last weights and the moving
    average. Checkpoints hold the raw weights and the running sums, so runs resume exactly
    (a run resumed with another ``steps`` keeps the sums taken so far). A run stopped by
    ``max_minutes`` before the window starts returns its last weights."""
    eval_batch: int = 32
    """Held-out transitions per ``on_eval`` call (CDL: the CMI batch)."""
    log_every: int = 100
    """Log to TensorBoard and the progress bar every this many updates."""
    checkpoint_minutes: float = 5.0
    """Checkpoint after this much wall time since the last checkpoint."""
    checkpoint_every: int | None = None
    """Also checkpoint every this many updates."""
    num_threads: int = dataclasses.field(default=1, metadata=_flag("--threads"))
    """torch intra-op threads. The heavy part of CDL (the fused feature kernel) runs on the Rust
    thread pool (``RAYON_NUM_THREADS``, default all cores); on a 2-core machine one torch thread
    for the remaining small tensor ops is fastest, as OpenMP threads otherwise contend with it."""
    fused_update: bool = dataclasses.field(default=True, metadata=_flag("--autograd"))
    """Let models compute each update in one fused Rust pass where they can (CDL on the chemical
    and physical environments: ``CDL.loss_backward``); False (``--autograd``) trains with torch
    autograd, the same loss and gradients up to float rounding, several times slower
    (``cdl bench train`` measures the ratio)."""
    progress: bool = True
    """Show a progress bar."""
    device: str = "cpu"
    """Where the model trains: cpu, cuda or cuda:N. The fused Rust passes (``fused_update``)
    run on the CPU only, so a cuda run trains with torch autograd; its results match a CPU
    run's in distribution, not bit for bit. The returned model, saved weights and checkpoints
    are on the CPU, and a run may resume on another device."""

    def __post_init__(self) -> None:
        check_dataclass(self)

    def family(self) -> Any:
        """The registry record of :attr:`env` (:func:`cdl.envs.get_family`)."""
        from cdl.envs import get_family

        return get_family(self.env)

    def validate(self) -> None:
        """Raise ``ValueError`` (``TypeError`` for a wrong type) naming the first invalid
        field: types, finiteness and ranges of every number (the model's ``Config`` fields
        included), before anything is allocated."""
        from cdl.models import METHODS

        check_dataclass(self)
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {sorted(METHODS)}, got {self.method!r}")
        family = self.family()
        if family.requires_data and not self.data:
            raise ValueError(family.requires_data)
        if self.variables is not None and "variables" not in family.config_fields:
            raise ValueError(
                f"variables= describes a user's own data: use env='data' (got env={self.env!r})"
            )
        positive = ("horizon", "batch_size", "steps", "eval_every", "eval_batch", "log_every")
        for name in (*positive, "collect_envs", "num_threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_transitions is not None and self.num_transitions < 2:
            raise ValueError(f"num_transitions must be >= 2, got {self.num_transitions}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be in [0, {MAX_SEED}], got {self.seed}")
        if self.num_threads > MAX_THREADS:
            raise ValueError(f"num_threads must be <= {MAX_THREADS}, got {self.num_threads}")
        if self.collect_envs > MAX_ENVS:
            raise ValueError(f"collect_envs must be <= {MAX_ENVS:,}, got {self.collect_envs:,}")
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
        check_device(self.device)
        self.model_config()  # unknown or invalid model fields

    def env_arguments(self) -> dict[str, Any]:
        """Keyword arguments of the env constructor (besides ``num_envs`` and ``seed``): the
        fields the env's family names (:attr:`cdl.envs.EnvFamily.config_fields`), then
        :attr:`env_kwargs`."""
        return dict(self.family().env_arguments(self))

    def label(self) -> str:
        """A short name of the env configuration (``"chemical collider10"``)."""
        return str(self.family().describe(self.env_arguments()))

    def model_config(self) -> Any:
        """The method's ``Config``: the env's defaults (``Config.for_env``) with :attr:`model`
        applied."""
        from cdl.models import METHODS

        cls = METHODS[self.method].Config
        check_fields(cls, self.model)
        family = self.family()
        variant = family.variant(self.env_arguments())
        base = cls.for_env(self.env, variant).to_dict()
        cfg = cls.from_dict({**base, **self.model})
        # Types and finiteness of the overridden fields first, so that a string or a NaN is
        # named here rather than failing a comparison inside the Config's own checks.
        try:
            check_dataclass(cfg, only=self.model)
        except (TypeError, ValueError) as exc:
            raise type(exc)(f"model field: {exc}") from exc
        cfg.validate()
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_run(cls, run_dir: str | os.PathLike[str]) -> TrainConfig:
        """The config stored in the run directory ``run_dir`` (``train_config.json``)."""
        path = Path(run_dir) / "train_config.json"
        if not path.exists():
            raise ValueError(f"{run_dir} is not a training run: {path} does not exist")
        try:
            data = json.loads(path.read_text())
            if not isinstance(data, dict):
                raise ValueError(f"expected a JSON object, got {type(data).__name__}")
            return cls.from_dict(data)
        except (OSError, UnicodeDecodeError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a valid training config ({exc})") from exc

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        check_fields(cls, data)
        return cls(**data)
