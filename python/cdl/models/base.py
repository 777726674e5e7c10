"""The interface every dynamics model implements (CDL and the baselines).

A dynamics model learns ``p(s_{t+1} | s_t, a_t)`` over the state variables of a
:class:`~cdl.spec.VariableSpec`. Observations are float tensors ``[B, d]`` (categorical values as
float class indices); discrete actions are int64 ``[B]``, continuous ones float ``[B, n]``.
Training uses ``H``-step segments from single episodes: ``obs [B, H + 1, d]`` and
``actions [B, H]`` (or ``[B, H, n]``).

Methods that learn a causal graph return ``(d, d + 1)`` edge scores from :meth:`graph_scores`
(row = effect, column = cause, last column = the action, as everywhere in :mod:`cdl.graph`) and a
``threshold``; :meth:`causal_graph` is ``scores >= threshold`` with the diagonal switched on
(Assumption A3). The training loop (:mod:`cdl.train`), evaluation and planning only use the
methods below, so every model in :data:`cdl.models.METHODS` is trained and evaluated the same way.

Models are saved as two files: ``<stem>.safetensors`` (parameters and buffers) and
``<stem>.json`` (method name, variable spec, config and the SHA-256 of the weights file), see
:meth:`DynamicsModel.save`; :meth:`DynamicsModel.load` verifies the digest and refuses
non-finite weights.
"""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from cdl._config_fields import check_fields as check_config_fields
from cdl._io import atomic_json, atomic_write
from cdl.spec import VariableSpec

__all__ = ["DynamicsModel", "ModelConfig", "check_config_fields", "check_finite", "read_json"]

C = TypeVar("C", bound="ModelConfig")
M = TypeVar("M", bound="DynamicsModel")


@dataclasses.dataclass
class ModelConfig:
    """Base of every model's ``Config`` dataclass (hyperparameters of one method).

    Subclasses add fields (all with defaults); the paper's settings for an environment come
    from its registry record (:attr:`cdl.envs.EnvFamily.model_defaults`), which :meth:`for_env`
    applies. ``validate`` raises ``ValueError`` naming the bad field.
    """

    method: ClassVar[str] = ""
    """The method whose per-environment defaults apply (set by :func:`cdl.models.register`)."""

    @classmethod
    def for_env(cls: type[C], env_name: str, variant: str | None = None) -> C:
        """The paper's configuration for the registered environment ``env_name`` and its
        ``variant`` (chemical: the graph name)."""
        from cdl.envs import get_family

        return cls.from_dict(get_family(env_name).model_defaults(cls.method, variant))

    def validate(self) -> None:
        """Raise ``ValueError`` for an invalid field value (subclasses extend this)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any]) -> C:
        """Build from :meth:`to_dict` output; unknown keys raise ``ValueError``."""
        check_config_fields(cls, data)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for key, value in data.items():
            # JSON turns tuples into lists; restore the declared container type.
            if isinstance(value, list) and "tuple" in str(fields[key].type):
                value = tuple(value)
            kwargs[key] = value
        return cls(**kwargs)


class DynamicsModel(torch.nn.Module, abc.ABC):
    """A learned dynamics model over the variables of ``spec``.

    Subclasses set ``name`` (the ``--method`` name) and ``Config``, and implement :meth:`loss`,
    :meth:`log_prob` and :meth:`predict`; methods with a causal graph also override
    :meth:`graph_scores` and set ``threshold``.
    """

    name: ClassVar[str]
    Config: ClassVar[type[ModelConfig]]

    spec: VariableSpec
    config: ModelConfig
    static_targets: Tensor
    threshold: float | None
    """Edge threshold on :meth:`graph_scores`; ``None`` for methods without a graph."""
    stepwise_rollout: ClassVar[bool] = True
    """:meth:`rollout` is :meth:`predict` applied step by step, so a planner may step
    candidate sequences that share a prefix once (:func:`cdl.plan.score_with_model`). A
    subclass whose rollout carries more than the predicted state sets it ``False``."""

    def __init__(self, spec: VariableSpec, config: ModelConfig) -> None:
        super().__init__()
        if not isinstance(spec, VariableSpec):
            raise TypeError(f"spec must be a cdl.spec.VariableSpec, got {type(spec).__name__}")
        if not isinstance(config, self.Config):
            raise TypeError(
                f"config must be a {type(self).__name__}.Config, got {type(config).__name__}"
            )
        config.validate()
        self.spec = spec
        self.config = config
        self.threshold = None
        self.register_buffer("static_targets", torch.zeros(len(spec), dtype=torch.bool))
        """``[d]`` bool: the variables whose value never changed in a training transition
        (``s_j(t+1) == s_j(t)`` in every one), set by :meth:`fit_normalization`. Their
        next value is their current one in all the data, so the data shows no cause of them
        but themselves: graph scores put 0 in their rows off the diagonal."""

    # ------------------------------------------------------------------ training / prediction
    @abc.abstractmethod
    def loss(self, obs: Tensor, actions: Tensor, step: int) -> tuple[Tensor, dict[str, float]]:
        """Training objective (minimised) for one update and scalars to log.

        ``obs [B, H + 1, d]`` float, ``actions [B, H]`` int64 or ``[B, H, n]`` float: ``H``-step
        segments from one episode each. ``step`` is the update index (0-based).
        """

    def loss_backward(
        self, obs: Tensor, actions: Tensor, step: int
    ) -> tuple[float, dict[str, float]]:
        """:meth:`loss` of one update with its gradient accumulated into the parameters'
        ``.grad`` (as ``loss.backward()`` does); returns the loss value and the scalars to log.

        Models may compute both in one fused pass (CDL on categorical variables does); the
        default is autograd on :meth:`loss`.
        """
        loss, info = self.loss(obs, actions, step)
        loss.backward()
        return float(loss.detach()), info

    def update(
        self, obs: Tensor, actions: Tensor, step: int, optimizer: torch.optim.Optimizer
    ) -> tuple[float, dict[str, float]]:
        """One training update: :meth:`loss_backward` on fresh gradients, then one step of
        ``optimizer`` (through :func:`cdl.optim.adam_step`: on the Rust thread pool where the
        optimizer is a plain Adam). Returns what :meth:`loss_backward` returns."""
        from cdl.optim import adam_step

        optimizer.zero_grad(set_to_none=True)
        loss, info = self.loss_backward(obs, actions, step)
        adam_step(optimizer)
        return loss, info

    @abc.abstractmethod
    def log_prob(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """``[B, d]`` per-variable log-likelihood of ``next_obs`` under the inference-time
        predictor (for CDL the parents-only, i.e. causal, model)."""

    @abc.abstractmethod
    def predict(self, obs: Tensor, action: Tensor) -> Tensor:
        """``[B, d]`` most likely next state (class index of categorical variables, mean of
        continuous ones) under the inference-time predictor."""

    def rollout(self, obs: Tensor, actions: Tensor) -> Tensor:
        """Predict ``H`` steps ahead for a batch of candidate action sequences.

        ``obs [B, d]``, ``actions [B, H]`` (or ``[B, H, n]``) -> ``[B, H, d]``: entry ``k`` is
        the prediction after ``actions[:, : k + 1]``. A planner passes population x candidates
        flattened into ``B``.
        """
        if actions.ndim < 2:
            raise ValueError(
                f"actions must be [B, H] or [B, H, n], got shape {tuple(actions.shape)}"
            )
        states = []
        state = obs
        for t in range(actions.shape[1]):
            state = self.predict(state, actions[:, t])
            states.append(state)
        return torch.stack(states, dim=1)

    # ------------------------------------------------------------------ normalisation
    def fit_normalization(self, obs: npt.ArrayLike, next_obs: npt.ArrayLike) -> None:
        """Standardise the continuous variables with statistics of training transitions.

        ``obs`` and ``next_obs`` are ``[N, d]``. Continuous inputs enter the network as
        ``(x - mean) / std`` of ``obs``, and the predicted Normal means are
        ``mean + std * output`` with the mean and std of ``next_obs`` (of ``next_obs - obs``
        for residual heads), so that the network works in units of each variable's spread:
        a variable with std 0.01 is predicted as precisely, relative to its spread, as one
        with std 1. The statistics are buffers (saved with the weights). A constant input gets
        scale 1; a constant target gets scale 0, so it is predicted as its constant (a residual
        head: as unchanged). Categorical variables are untouched, and so is a model without an
        ``encoder`` and ``heads``. It also records :attr:`static_targets`, for every model.
        :func:`cdl.train.train` calls this once, before the first update.
        """
        x = np.asarray(obs, dtype=np.float64)
        y = np.asarray(next_obs, dtype=np.float64)
        self.mark_static_targets(x, y)  # checks the shapes
        encoder, heads = getattr(self, "encoder", None), getattr(self, "heads", None)
        if encoder is None or heads is None:
            return
        continuous = np.array([not v.is_categorical for v in self.spec.state])

        def loc_scale(values: npt.NDArray[np.float64], constant: float) -> tuple[Tensor, Tensor]:
            loc = np.where(continuous, values.mean(axis=0), 0.0)
            std = values.std(axis=0)
            small = std <= 1e-8 * np.maximum(1.0, np.abs(loc))
            scale = np.where(continuous & ~small, std, np.where(continuous, constant, 1.0))
            return (
                torch.as_tensor(loc, dtype=torch.float32),
                torch.as_tensor(scale, dtype=torch.float32),
            )

        encoder.set_normalization(*loc_scale(x, 1.0))
        targets = y - x if heads.residual else y
        # A target that never varies in the data is predicted as its constant: unit 0. With
        # unit 1 the mean would be off by the network's output in the variable's own units (a
        # residual head of a fixed cube's position, a few centimetres off, scored -870 nats).
        loc, scale = loc_scale(targets, 0.0)
        out = list(heads.outputs)
        heads.set_normalization(loc[out], scale[out])

    def mark_static_targets(self, obs: npt.ArrayLike, next_obs: npt.ArrayLike) -> None:
        """Set :attr:`static_targets` from ``obs`` and ``next_obs`` (``[N, d]`` each): the
        variables equal in both in every row. :meth:`fit_normalization` calls it; a loop whose
        data grow after the normalisation is fitted (the collection policies' joint loop)
        calls it again on the new data."""
        x, y = np.asarray(obs), np.asarray(next_obs)
        d = len(self.spec)
        if x.ndim != 2 or x.shape[1] != d or y.shape != x.shape or len(x) == 0:
            raise ValueError(
                f"obs and next_obs must both have shape [N, {d}] with N >= 1, "
                f"got {x.shape} and {y.shape}"
            )
        static = torch.from_numpy(np.all(x == y, axis=0))
        self.static_targets.copy_(static.to(self.static_targets.device))

    # ------------------------------------------------------------------ causal graph
    def graph_scores(self) -> npt.NDArray[np.float64] | None:
        """``(d, d + 1)`` float edge scores, or ``None`` for methods without a graph."""
        return None

    def zero_static_rows(self, scores: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """``scores (d, d + 1)`` with 0 off the diagonal in the rows of :attr:`static_targets`
        (a copy; the scores of methods with a graph pass through it)."""
        out = np.array(scores, dtype=np.float64)
        d = len(self.spec)
        off = self.static_targets.cpu().numpy()[:, None] & ~np.eye(d, d + 1, dtype=bool)
        out[off] = 0.0
        return out

    def _load_from_state_dict(
        self,
        state_dict: dict[str, Any],
        prefix: str,
        local_metadata: dict[str, Any],
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        # Weights saved before ``static_targets`` existed load with none marked static.
        state_dict.setdefault(prefix + "static_targets", torch.zeros_like(self.static_targets))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def causal_graph(self) -> npt.NDArray[np.bool_] | None:
        """Boolean ``(d, d + 1)`` graph: ``scores >= threshold``, the diagonal on (A3)."""
        scores = self.graph_scores()
        if scores is None or self.threshold is None:
            return None
        graph = np.asarray(scores) >= self.threshold
        d = graph.shape[0]
        graph[np.arange(d), np.arange(d)] = True
        return graph

    def on_eval(self, obs: Tensor, action: Tensor, next_obs: Tensor, step: int) -> dict[str, float]:
        """Periodic hook on a held-out batch of one-step transitions (CDL: update the CMI EMA).

        Returns scalars to log; the default does nothing.
        """
        return {}

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write ``<path>.safetensors`` and ``<path>.json`` (each atomically).

        ``path`` may end in ``.safetensors``; the suffix is replaced.
        """
        from safetensors.torch import save

        stem = _stem(path)
        stem.parent.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        meta = {
            "method": self.name,
            "spec": self.spec.to_dict(),
            "config": self.config.to_dict(),
            "threshold": self.threshold,
        }
        weights = _with(stem, ".safetensors")
        data = save(tensors)
        meta["weights_sha256"] = hashlib.sha256(data).hexdigest()
        atomic_write(weights, data)
        atomic_json(_with(stem, ".json"), meta)

    @classmethod
    def load(cls: type[M], path: str | os.PathLike[str]) -> M:
        """Load a model written by :meth:`save`.

        Called on :class:`DynamicsModel` it dispatches on the saved method name; called on a
        subclass it checks the name. Raises ``ValueError`` naming the file for a missing or
        unreadable file, another method, NaN or infinite weights, or weights that do not fit the
        saved spec and config.
        """
        from safetensors.torch import load

        from cdl.models import METHODS

        stem = _stem(path)
        meta_path, weights = _with(stem, ".json"), _with(stem, ".safetensors")
        for p in (meta_path, weights):
            if not p.exists():
                raise ValueError(f"no saved model at {stem}: {p} does not exist")
        meta = read_json(meta_path, "a saved model's metadata")
        method = meta.get("method")
        if method not in METHODS:
            raise ValueError(f"{meta_path}: unknown method {method!r}; known: {sorted(METHODS)}")
        klass = METHODS[method]
        if cls is not DynamicsModel and not issubclass(klass, cls):
            raise ValueError(f"{meta_path} holds a {method!r} model, not a {cls.__name__}")
        try:
            spec = VariableSpec.from_dict(meta["spec"])
            model = klass(spec, klass.Config.from_dict(meta["config"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{meta_path}: not a valid model description ({exc})") from exc
        threshold = meta.get("threshold")
        if threshold is not None and not (
            isinstance(threshold, (int, float))
            and not isinstance(threshold, bool)
            and math.isfinite(threshold)
        ):
            raise ValueError(f"{meta_path}: threshold must be a finite number, got {threshold!r}")
        try:
            data = weights.read_bytes()
            tensors = load(data)
        except Exception as exc:  # safetensors raises its own SafetensorError, or OSError
            raise ValueError(f"{weights}: not a readable safetensors file ({exc})") from exc
        check_finite(tensors, weights)
        try:
            model.load_state_dict(tensors)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()
            reason = " ".join(line.strip() for line in first[:3])
            raise ValueError(f"{weights} does not fit the saved spec and config: {reason}") from exc
        digest = meta.get("weights_sha256")
        if digest is not None and hashlib.sha256(data).hexdigest() != digest:
            raise ValueError(
                f"{weights}: its SHA-256 does not match the one {meta_path} records (the file "
                "was changed or corrupted)"
            )
        model.threshold = None if threshold is None else float(threshold)
        return model  # type: ignore[return-value]

    # ------------------------------------------------------------------ input checks
    def check_batch(self, obs: Tensor, action: Tensor, next_obs: Tensor | None = None) -> None:
        """Raise ``ValueError`` unless ``obs [B, d]``, ``action`` and ``next_obs`` fit the spec."""
        d = len(self.spec)
        if obs.ndim != 2 or obs.shape[1] != d:
            raise ValueError(f"obs must have shape [B, {d}], got {tuple(obs.shape)}")
        b = obs.shape[0]
        if self.spec.action.is_discrete:
            if action.shape != (b,):
                raise ValueError(
                    f"discrete action must have shape [{b}], got {tuple(action.shape)}"
                )
        elif action.shape != (b, self.spec.action.n):
            raise ValueError(
                f"continuous action must have shape [{b}, {self.spec.action.n}], "
                f"got {tuple(action.shape)}"
            )
        if next_obs is not None and next_obs.shape != obs.shape:
            raise ValueError(
                f"next_obs must have the shape of obs {tuple(obs.shape)}, "
                f"got {tuple(next_obs.shape)}"
            )


def read_json(path: Path, what: str) -> dict[str, Any]:
    """The JSON object in ``path``; ``ValueError`` naming the file when it is not readable or
    not a JSON object (``what`` says what the file should hold)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not readable as {what} (JSON: {exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected {what} (a JSON object), got {type(data).__name__}")
    return data


def check_finite(tensors: dict[str, Tensor], path: str | os.PathLike[str]) -> None:
    """``ValueError`` naming ``path`` and the tensor when a floating tensor holds NaN or inf."""
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise ValueError(
                f"{path}: tensor {name!r} holds {bad} NaN or infinite value(s); "
                "refusing to load non-finite weights"
            )


def _stem(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    return p.with_suffix("") if p.suffix in (".safetensors", ".json") else p


def _with(stem: Path, suffix: str) -> Path:
    return stem.with_name(stem.name + suffix)
