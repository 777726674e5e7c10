"""Shared training and inference for the baselines: one network, the variables' output heads.

The baselines (:mod:`~cdl.models.modular`, :mod:`~cdl.models.reg`, :mod:`~cdl.models.gnn`,
:mod:`~cdl.models.mlp`) differ only in the network that maps the encoded inputs ``(s_t, a_t)`` to
raw outputs of the per-variable heads (:class:`~cdl.models.layers.VariableHeads`: Categorical
logits, or a Normal with its std kept in ``std_range``). Everything else is the same as CDL's, so
that the comparison is about the network alone:

* inputs enter through :class:`~cdl.models.layers.InputEncoder` (one-hot categorical values and
  discrete actions), outputs leave through the same heads;
* the loss is the negative log-likelihood summed over the variables and an ``H``-step rollout,
  ``sum_{t=1..H} sum_j -log p(s^j_t | s_hat_{t-1}, a_{t-1})`` with ``s_hat_0 = s_0``, the model's
  own predictions fed back exactly as CDL does (categorical ones as straight-through
  Gumbel-softmax samples, continuous ones as the predicted mean), averaged over the batch;
* :meth:`~cdl.models.base.DynamicsModel.log_prob` and ``predict`` use the inference network
  (for Reg: the mask thresholded at 0.5).

A subclass implements :meth:`PredictorModel.network` and may sample per-segment randomness for
training in :meth:`PredictorModel.training_context` (Reg's edge mask) and add a
:meth:`PredictorModel.penalty` (Reg's L1 term).
"""

from __future__ import annotations

import abc
import itertools
from collections.abc import Sequence

import torch
from torch import Tensor

from cdl.models.base import DynamicsModel
from cdl.models.layers import InputEncoder, VariableHeads
from cdl.spec import VariableSpec

__all__ = ["PredictorModel", "check_std_range", "check_widths", "mlp", "num_parameters"]


def num_parameters(model: torch.nn.Module) -> int:
    """Number of trainable scalars of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def mlp(widths: Sequence[int]) -> torch.nn.Sequential:
    """Linear layers between consecutive ``widths``, ReLU between them (none after the last)."""
    layers: list[torch.nn.Module] = []
    for n, (w_in, w_out) in enumerate(itertools.pairwise(widths)):
        if n:
            layers.append(torch.nn.ReLU())
        layers.append(torch.nn.Linear(w_in, w_out))
    return torch.nn.Sequential(*layers)


def check_widths(name: str, widths: Sequence[int], allow_empty: bool = True) -> None:
    """Raise ``ValueError`` unless ``widths`` is a list of positive layer widths."""
    if not allow_empty and not widths:
        raise ValueError(f"{name} needs at least one width, got {tuple(widths)}")
    if any(int(w) < 1 for w in widths):
        raise ValueError(f"{name} widths must be >= 1, got {tuple(widths)}")


def check_std_range(std_range: Sequence[float]) -> None:
    lo, hi = std_range
    if not 0.0 < lo <= hi:
        raise ValueError(f"std_range must satisfy 0 < low <= high, got {tuple(std_range)}")


class PredictorModel(DynamicsModel):
    """A dynamics model given by ``network(encoded inputs) -> raw head outputs [d, out_dim, N]``.

    Subclasses call :meth:`_build_io` in ``__init__`` before creating their layers.
    """

    encoder: InputEncoder
    heads: VariableHeads

    def _build_io(
        self,
        spec: VariableSpec,
        std_range: Sequence[float],
        residual: bool,
        std_relative: bool = False,
    ) -> None:
        self.encoder = InputEncoder(spec)
        self.heads = VariableHeads(
            spec,
            std_range=(float(std_range[0]), float(std_range[1])),
            residual=residual,
            std_relative=std_relative,
        )
        self.residual = bool(residual)

    # ------------------------------------------------------------------ to override
    @abc.abstractmethod
    def network(self, groups: list[Tensor], context: object) -> Tensor:
        """Raw head outputs ``[d, out_dim, N]`` from :class:`InputEncoder` groups ``[m, k, N]``.

        ``context`` is ``None`` at inference time, or what :meth:`training_context` returned.
        """

    def training_context(self, batch_size: int, device: torch.device) -> object:
        """Randomness drawn once per training segment (default: none)."""
        return None

    def penalty(self, step: int) -> tuple[Tensor | None, dict[str, float]]:
        """A regulariser added to the loss at update ``step`` (default: none)."""
        return None, {}

    # ------------------------------------------------------------------ the interface
    def _values(self, obs: Tensor) -> Tensor:
        return obs.T.contiguous()  # [d, N]

    def log_prob(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        self.check_batch(obs, action, next_obs)
        out = self.network(self.encoder.encode(obs, action), None)
        return self.heads.log_prob(out, self._values(next_obs), self._values(obs)).T

    def predict(self, obs: Tensor, action: Tensor) -> Tensor:
        self.check_batch(obs, action)
        out = self.network(self.encoder.encode(obs, action), None)
        return self.heads.mode(out, self._values(obs)).T

    def loss(self, obs: Tensor, actions: Tensor, step: int) -> tuple[Tensor, dict[str, float]]:
        d = len(self.spec)
        if obs.ndim != 3 or obs.shape[2] != d or obs.shape[1] < 2:
            raise ValueError(
                f"obs must have shape [B, H + 1, {d}] with H >= 1, got {tuple(obs.shape)}"
            )
        b, horizon = obs.shape[0], obs.shape[1] - 1
        if actions.shape[:2] != (b, horizon):
            raise ValueError(
                f"actions must start with shape [{b}, {horizon}], got {tuple(actions.shape)}"
            )
        context = self.training_context(b, obs.device)
        groups = self.encoder.encode(obs[:, 0], actions[:, 0])
        current = self._values(obs[:, 0])
        nll = torch.zeros((), device=obs.device)
        for t in range(horizon):
            out = self.network(groups, context)
            lp = self.heads.log_prob(out, self._values(obs[:, t + 1]), current)  # [d, B]
            nll = nll - lp.sum(dim=0).mean()
            if t + 1 < horizon:
                state_groups = self.heads.feedback(out, self.encoder, current)
                action = self.encoder.encode_action(actions[:, t + 1], obs.dtype)
                groups = [*state_groups, action]
                if self.residual:
                    current = self.heads.mode(out, current)
        info = {"nll": float(nll.detach()) / horizon}
        extra, extra_info = self.penalty(step)
        total = nll if extra is None else nll + extra
        info.update(extra_info)
        return total, info
