"""Reg: regularisation-based causal dynamics learning (Wang et al. 2021), a baseline of Sec. 4.2.

The network is CDL's (:mod:`cdl.models.modular`), but the causal mask is a learned parameter
instead of being inferred from CMI. Each edge ``s_i -> s_j'`` (and ``a -> s_j'``) is a Bernoulli
variable with success probability ``p_ji = sigmoid(theta_ji)``. During training a mask
``M ~ Bernoulli(p)`` is drawn per sample (and kept for the ``H`` steps of its segment) with the
Gumbel-sigmoid trick: with logistic noise ``L``, ``y = sigmoid((theta + L) / tau)`` and the hard
mask ``M = [y > 0.5]`` (exactly Bernoulli(``p``) for any temperature ``tau``) is used forward,
while the gradient flows through ``y`` (straight-through). The features are multiplied by the
mask before the max over inputs, ``h_j = max_i M_ji f_j^i`` (as in the authors' release): a
masked input contributes exactly 0 whatever its value, and ``d h_j / d M_ji = f_j^i`` where
input ``i`` holds the max, which also tells a masked input whether switching it on would help.
(CDL sets masked features to ``-inf`` instead; that gives a mask no gradient.)

The objective adds an L1 penalty on the edge probabilities,
``lambda * sum_{j, i != j} p_ji``, from update ``penalty_start`` on (paper: lambda = 0.002 from
100K updates for chemical, 0.001 from 750K for manipulation, 0 for physical). The diagonal is
present by Assumption A3: never masked, never penalised.

At inference the mask is ``p >= 0.5`` (the rule-of-thumb threshold, ``threshold``); the graph
scores are the edge probabilities ``p`` (:meth:`Reg.graph_scores`), which evaluation also
thresholds at the best-F1 value, as the paper does for CDL.
"""

from __future__ import annotations

import dataclasses
import math
from typing import cast

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from cdl.models import register
from cdl.models.modular import Modular, ModularConfig
from cdl.spec import VariableSpec

__all__ = ["Reg", "RegConfig"]


@dataclasses.dataclass
class RegConfig(ModularConfig):
    """Hyperparameters of :class:`Reg`: CDL's architecture plus the mask and its penalty."""

    penalty: float = 0.002
    """L1 coefficient ``lambda`` on the (off-diagonal) edge probabilities."""
    penalty_start: int = 100_000
    """First update index at which the penalty is applied."""
    threshold: float = 0.5
    """Edge threshold on the probabilities (inference mask and :meth:`Reg.causal_graph`)."""
    init_prob: float = 0.6
    """Initial probability of every edge: all edges start on at inference (like CDL's), but close
    enough to 0.5 that the Adam steps of a short run can still switch them (at lr 3e-4 a logit
    moves at most about 0.3 per 1000 updates)."""
    temperature: float = 1.0
    """Gumbel-sigmoid temperature ``tau`` (shapes the gradient only)."""

    def validate(self) -> None:
        super().validate()
        if self.penalty < 0:
            raise ValueError(f"penalty must be >= 0, got {self.penalty}")
        if self.penalty_start < 0:
            raise ValueError(f"penalty_start must be >= 0, got {self.penalty_start}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {self.threshold}")
        if not 0.0 < self.init_prob < 1.0:
            raise ValueError(f"init_prob must be in (0, 1), got {self.init_prob}")
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")


@register
class Reg(Modular):
    """CDL's network with a learned Bernoulli edge mask and an L1 penalty; see the module doc."""

    name = "reg"
    Config = RegConfig
    config: RegConfig
    _diag: Tensor

    def __init__(self, spec: VariableSpec, config: RegConfig | None = None) -> None:
        super().__init__(spec, config if config is not None else RegConfig())
        d = len(spec)
        p = float(self.config.init_prob)
        self.edge_logits = torch.nn.Parameter(torch.full((d, d + 1), math.log(p / (1 - p))))
        self.threshold = float(self.config.threshold)
        self.register_buffer("_diag", torch.eye(d, d + 1, dtype=torch.bool), persistent=False)

    def edge_probs(self) -> Tensor:
        """``(d, d + 1)`` edge probabilities ``sigmoid(theta)`` (row = effect, column = cause)."""
        return torch.sigmoid(self.edge_logits)

    def graph_scores(self) -> npt.NDArray[np.float64]:
        return self.zero_static_rows(self.edge_probs().detach().cpu().numpy())

    def training_context(self, batch_size: int, device: torch.device) -> object:
        """A straight-through Gumbel-sigmoid mask per sample, ``[S, J, B]`` in slot order: 0/1
        forward, the gradient of ``sigmoid((theta + L) / tau)`` backward; diagonal fixed at 1."""
        logits = self.encoder.to_slots(self.edge_logits)[:, :, None]  # [S, J, 1]
        u = torch.rand(*logits.shape[:2], batch_size, device=device).clamp_(1e-6, 1 - 1e-6)
        noisy = logits + torch.log(u) - torch.log1p(-u)
        soft = torch.sigmoid(noisy / self.config.temperature)
        mask = (noisy > 0).to(soft.dtype) + (soft - soft.detach())  # exactly 0 or 1 forward
        diag = self.encoder.to_slots(self._diag)[:, :, None]
        return torch.where(diag, torch.ones_like(mask), mask)

    def pool(self, groups: list[Tensor], context: object) -> Tensor:
        """``h_j = max_i M_ji f_j^i`` (:meth:`PerInputFeatures.pool_zeroed`, fused when linear)."""
        if context is None:  # inference: the thresholded graph, diagonal on
            keep = (self.edge_probs() >= self.config.threshold) | self._diag
            mask = self.encoder.to_slots(keep).to(groups[0].dtype)  # [S, J]
        else:
            mask = cast(Tensor, context)  # [S, J, B]
        return self.features.pool_zeroed(groups, mask)

    def penalty(self, step: int) -> tuple[Tensor | None, dict[str, float]]:
        probs = self.edge_probs()
        off = probs.masked_fill(self._diag, 0.0).sum()
        info = {"edge_prob_sum": float(off.detach())}
        if self.config.penalty == 0 or step < self.config.penalty_start:
            return None, info
        return self.config.penalty * off, info
