"""Intrinsic rewards of the transition-collection policies (paper Sec. 3.4, Eq. 5; Sec. 5.2.3).

Both rewards are computed from the live :class:`~cdl.models.cdl.CDL` model on a batch of
transitions ``(s, a, s')``, in one encoding of the batch
(:meth:`~cdl.models.cdl.CDL.dense_and_causal_log_prob`):

* **PredDiff** (Eq. 5): the prediction difference between the dense model and the causal model
  of the current graph,

      r = tanh(tau * sum_j log p(s_j' | s, a) / p(s_j' | PA_j)).

  Where the current graph holds every parent that matters, the two predictors agree and ``r`` is
  about 0; where the graph misses a parent that the transition exposes, the dense model predicts
  ``s_j'`` better and ``r > 0``. The paper does not give ``tau``. The authors' release divides
  the log ratio by twice its running standard deviation (an exponential moving average with
  discount 0.99, started at 1) instead of a fixed ``tau``: ``normalize=True`` does that
  (``tau`` then multiplies the normalised ratio). The default here is a fixed ``tau = 1``: the
  log ratio is in nats, a transition that the dense model finds ``e`` times likelier than the
  causal one gets ``tanh(1) = 0.76``; the reward of a batch then depends on the model only,
  not on the batches before it.
* **Curiosity**: the paper's "prediction error of the causal model". Here it is the causal
  model's negative log-likelihood ``-sum_j log p(s_j' | PA_j)`` (cross-entropy for categorical
  variables, for continuous ones a squared error in units of the predicted std plus the log std),
  standardised by its running mean and standard deviation (discount 0.99, as the release does
  for its curiosity term; the first batch sets them) and squashed:
  ``r = tanh(tau * (nll - mean) / (2 std))``. A NLL has no natural zero (continuous densities
  exceed 1), so it must be centred; the likelihood is the error measure CDL trains, and it
  covers categorical and continuous variables alike.

:class:`IntrinsicReward` keeps the running statistics; they are part of a collection run's
checkpoint (:meth:`IntrinsicReward.state_dict`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from cdl.models.cdl import CDL

__all__ = ["REWARDS", "IntrinsicReward", "RewardKind", "log_ratio"]

RewardKind = Literal["preddiff", "curiosity"]
REWARDS: tuple[RewardKind, ...] = ("preddiff", "curiosity")
RUNNING_DISCOUNT = 0.99
"""Discount of the running mean / std (the authors' release)."""


def log_ratio(
    model: CDL, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(sum_j log p(s_j'|s,a) - log p(s_j'|PA_j), -sum_j log p(s_j'|PA_j))`` per transition
    (``[B]`` each, float64): PredDiff's log ratio and the causal model's NLL."""
    dense, causal = model.dense_and_causal_log_prob(obs, action, next_obs)
    diff = (dense - causal).sum(dim=1).to(torch.float64).numpy()
    nll = (-causal.sum(dim=1)).to(torch.float64).numpy()
    return diff, nll


@dataclasses.dataclass
class IntrinsicReward:
    """A PredDiff or Curiosity reward (module docstring) with its running statistics.

    Args:
        kind: ``"preddiff"`` or ``"curiosity"``.
        tau: the scale inside ``tanh`` (> 0).
        normalize: PredDiff only: divide the log ratio by twice its running std (the release).
            Curiosity is always standardised.
    """

    kind: RewardKind = "preddiff"
    tau: float = 1.0
    normalize: bool = False
    mean: float = 0.0
    std: float = 1.0
    batches: int = 0
    """Batches seen by the running statistics; the first one sets them (the release starts at
    mean 0, std 1, which saturates the first rewards of a large NLL)."""

    def __post_init__(self) -> None:
        if self.kind not in REWARDS:
            raise ValueError(f"kind must be one of {REWARDS}, got {self.kind!r}")
        if not (isinstance(self.tau, (int, float)) and np.isfinite(self.tau) and self.tau > 0):
            raise ValueError(f"tau must be a finite number > 0, got {self.tau!r}")

    def raw(
        self, model: CDL, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
    ) -> npt.NDArray[np.float64]:
        """The unsquashed quantity per transition: PredDiff's log ratio or Curiosity's NLL."""
        diff, nll = log_ratio(model, obs, action, next_obs)
        return diff if self.kind == "preddiff" else nll

    def __call__(
        self, model: CDL, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
    ) -> npt.NDArray[np.float64]:
        """The rewards ``[B]`` of a batch; updates the running statistics where they are used
        (after scoring the batch with the statistics before it, as the release does)."""
        x = self.raw(model, obs, action, next_obs)
        if self.kind == "preddiff" and not self.normalize:
            return np.tanh(self.tau * x)
        if x.size and self.batches == 0:
            self.mean, self.std = float(x.mean()), float(x.std())
        centre = self.mean if self.kind == "curiosity" else 0.0
        reward = np.tanh(self.tau * (x - centre) / (2.0 * max(self.std, 1e-8)))
        if x.size:
            g = RUNNING_DISCOUNT
            self.mean = g * self.mean + (1 - g) * float(x.mean())
            self.std = g * self.std + (1 - g) * float(x.std())
            self.batches += 1
        return reward

    def state_dict(self) -> dict[str, Any]:
        """Everything that determines future rewards (for checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> IntrinsicReward:
        """The reward of :meth:`state_dict`."""
        return cls(**state)
