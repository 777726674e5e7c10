"""Monolithic (``--method mlp``): one MLP from all inputs to all next-state variables, the model
most model-based RL uses (a baseline of Sec. 4.2).

The encodings of every state variable (one-hot or the value) and of the action are concatenated
into one vector ``x``; an MLP with ReLU hidden layers ``hidden`` (paper: [256, 256, 256] chemical
and physical, [512, 512, 512] manipulation) outputs the raw head outputs of all ``d`` variables at
once (Categorical logits, or Normal mean and scale, as in every model here). The loss is the
``H``-step negative log-likelihood of :mod:`cdl.models.predictor`.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from cdl.models import register
from cdl.models.base import ModelConfig
from cdl.models.predictor import PredictorModel, check_std_range, check_widths, mlp
from cdl.spec import VariableSpec

__all__ = ["Monolithic", "MonolithicConfig"]


@dataclasses.dataclass
class MonolithicConfig(ModelConfig):
    """Hyperparameters of :class:`Monolithic` (defaults: the paper's chemical settings)."""

    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden widths of the MLP."""
    std_range: tuple[float, float] = (0.001, 0.01)
    """Range of the Normal standard deviation of continuous variables."""
    std_relative: bool = False
    """Read ``std_range`` in units of each continuous variable's spread in the training data
    (of its change with ``residual``) instead of the data's own units (the paper's)."""
    residual: bool = False
    """Predict continuous variables as ``s_j + delta``."""

    def validate(self) -> None:
        check_widths("hidden", self.hidden)
        check_std_range(self.std_range)


@register
class Monolithic(PredictorModel):
    """One MLP over the concatenated inputs predicting every variable; see the module docstring."""

    name = "mlp"
    Config = MonolithicConfig
    config: MonolithicConfig

    def __init__(self, spec: VariableSpec, config: MonolithicConfig | None = None) -> None:
        super().__init__(spec, config if config is not None else MonolithicConfig())
        cfg = self.config
        self._build_io(spec, cfg.std_range, cfg.residual, cfg.std_relative)
        width_in = sum(v.input_size for v in spec.state) + spec.action.input_size
        self.out_dim = self.heads.out_dim
        self.mlp = mlp([width_in, *cfg.hidden, len(spec) * self.out_dim])

    def network(self, groups: list[Tensor], context: object) -> Tensor:
        n = groups[0].shape[-1]
        x = torch.cat([g.reshape(-1, n) for g in groups], dim=0).T  # [N, inputs]
        out = self.mlp(x)  # [N, d * out_dim]
        return out.reshape(n, len(self.spec), self.out_dim).permute(1, 2, 0)
