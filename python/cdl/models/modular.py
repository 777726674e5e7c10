"""Modular: CDL's network with nothing masked (a baseline of Sec. 4.2, after Ke et al. 2021).

For each predicted variable ``s_j'`` every input (the state variables and the action) has its own
feature extractor ``f_j^i``; ``h_j = max_i f_j^i`` over ALL inputs; a predictive network ``q_j``
gives the distribution of ``s_j'``. This is CDL's full model ``p(s_j' | s, a)`` trained alone:
the same layers, sizes and heads (each environment's record gives both the same architecture),
but no masked variants, no CMI and no graph, so each ``q_j`` may use every input, spurious ones
included. The loss is the ``H``-step negative log-likelihood of
:mod:`cdl.models.predictor`.
"""

from __future__ import annotations

import dataclasses

from torch import Tensor

from cdl.models import register
from cdl.models.base import ModelConfig
from cdl.models.layers import PerInputFeatures, PerVariableMLP
from cdl.models.predictor import PredictorModel, check_std_range, check_widths
from cdl.spec import VariableSpec

__all__ = ["ARCHITECTURE_FIELDS", "Modular", "ModularConfig"]

ARCHITECTURE_FIELDS = (
    "feature_dim",
    "extractor_hidden",
    "predictor_hidden",
    "std_range",
    "std_relative",
    "residual",
)
"""The fields CDL, Reg and Modular share (the paper uses one architecture for the three)."""


@dataclasses.dataclass
class ModularConfig(ModelConfig):
    """Hyperparameters of :class:`Modular`: CDL's architecture fields."""

    feature_dim: int = 64
    """``d_f``, the width of every feature extractor's output."""
    extractor_hidden: tuple[int, ...] = ()
    """Hidden widths of the feature extractors (paper: ``()``, linear)."""
    predictor_hidden: tuple[int, ...] = (64, 32)
    """Hidden widths of each predictive network ``q_j``."""
    std_range: tuple[float, float] = (0.001, 0.01)
    """Range of the Normal standard deviation of continuous variables."""
    std_relative: bool = False
    """Read ``std_range`` in units of each continuous variable's spread in the training data
    (of its change with ``residual``) instead of the data's own units (the paper's)."""
    residual: bool = False
    """Predict continuous variables as ``s_j + delta``."""

    def validate(self) -> None:
        if self.feature_dim < 1:
            raise ValueError(f"feature_dim must be >= 1, got {self.feature_dim}")
        check_widths("extractor_hidden", self.extractor_hidden)
        check_widths("predictor_hidden", self.predictor_hidden)
        check_std_range(self.std_range)


@register
class Modular(PredictorModel):
    """One network per predicted variable over all inputs; see the module docstring."""

    name = "modular"
    Config = ModularConfig
    config: ModularConfig

    def __init__(self, spec: VariableSpec, config: ModularConfig | None = None) -> None:
        super().__init__(spec, config if config is not None else self.Config())
        cfg = self.config
        d = len(spec)
        self._build_io(spec, cfg.std_range, cfg.residual, cfg.std_relative)
        self.features = PerInputFeatures(
            self.encoder, d, cfg.feature_dim, tuple(cfg.extractor_hidden)
        )
        self.predictor = PerVariableMLP(
            d, cfg.feature_dim, tuple(cfg.predictor_hidden), self.heads.out_dim
        )

    def pool(self, groups: list[Tensor], context: object) -> Tensor:
        """``h_j = max_i f_j^i`` over every input, ``[J, f, N]`` (the fused kernel when linear)."""
        return self.features.pool(groups)

    def network(self, groups: list[Tensor], context: object) -> Tensor:
        return self.predictor(self.pool(groups, context))
