"""The settings of a training run: :class:`TrainConfig` (one dataclass; ``cdl train``'s flags are
generated from its fields and their docs) and :data:`FAST_SETTINGS` (``--fast``)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Literal

from cdl._config_fields import check_fields

__all__ = ["FAST_SETTINGS", "RESUMABLE", "TrainConfig"]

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
~1000 of 32 (which suits 500K updates). ``model`` applies to CDL only."""


RESUMABLE = ("steps", "max_minutes", "progress", "out", "checkpoint_minutes", "checkpoint_every")
"""The fields a resumed run may change; every other one must equal the stored run's."""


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
    """Seeds the env, the data, the model and training."""
    out: str | None = None
    """Run directory; None trains in memory without files (the CLI's default:
    runs/ENV-METHOD-seedS)."""
    num_transitions: int | None = None
    """Transitions to collect (default: the env's, the paper's dataset size: chemical 100K,
    physical 2M)."""
    collect_envs: int = 64
    """Envs stepped together during collection."""
    data: str | None = None
    """Train on this dataset directory instead of collecting."""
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

    def family(self) -> Any:
        """The registry record of :attr:`env` (:func:`cdl.envs.get_family`)."""
        from cdl.envs import get_family

        return get_family(self.env)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field."""
        from cdl.models import METHODS

        if self.method not in METHODS:
            raise ValueError(f"method must be one of {sorted(METHODS)}, got {self.method!r}")
        family = self.family()
        if family.requires_data and not self.data:
            raise ValueError(family.requires_data)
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
        return cls.from_dict(json.loads(path.read_text()))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        check_fields(cls, data)
        return cls(**data)
