"""The reward predictor ``R(phi(s), a, g)`` of downstream task learning (paper Sec. 3.5, Eq. 7,
App. D.4, Table 10): an MLP over the abstract state (categorical variables one-hot, continuous
ones as values), the action (one-hot or its values) and the goal (each categorical entry
one-hot, a continuous one as its value), trained with the L1 loss."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from cdl.models.predictor import check_widths
from cdl.spec import VariableSpec

__all__ = ["RewardPredictor"]

_ACTIVATIONS: dict[str, type[torch.nn.Module]] = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}


class RewardPredictor(torch.nn.Module):
    """``R(phi(s), a, g)`` over the variables of ``spec`` (the kept ones of an abstraction) and
    a goal whose entry ``i`` has ``goal_classes[i]`` classes (0: a continuous entry): the
    ``hidden`` layers, each followed by its entry of ``activations`` (``"relu"`` or
    ``"tanh"``; ReLU each when ``None``), then a linear output (Table 10: Reach
    ``[128, 64]`` with ReLU, Tanh)."""

    def __init__(
        self,
        spec: VariableSpec,
        goal_classes: Sequence[int],
        hidden: Sequence[int] = (64, 64),
        activations: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        check_widths("hidden", hidden, allow_empty=False)
        acts = tuple(activations) if activations is not None else ("relu",) * len(hidden)
        if len(acts) != len(hidden) or any(a not in _ACTIVATIONS for a in acts):
            raise ValueError(
                f"activations must name one of {sorted(_ACTIVATIONS)} per hidden layer "
                f"({len(hidden)}), got {acts}"
            )
        self.activations = acts
        if any(int(c) < 0 for c in goal_classes):
            raise ValueError(
                f"goal_classes must be >= 0 each (0: continuous), got {tuple(goal_classes)}"
            )
        self.spec = spec
        self.goal_classes = tuple(int(c) for c in goal_classes)
        self._classes = [v.num_classes if v.is_categorical else 0 for v in spec.state]
        width = (
            sum(c or 1 for c in self._classes)
            + spec.action.input_size
            + sum(c or 1 for c in self.goal_classes)
        )
        layers: list[torch.nn.Module] = []
        for w_in, w_out, act in zip((width, *hidden), hidden, acts, strict=False):
            layers += [torch.nn.Linear(w_in, w_out), _ACTIVATIONS[act]()]
        layers.append(torch.nn.Linear(hidden[-1], 1))
        self.net = torch.nn.Sequential(*layers)

    def encode(self, obs: Tensor, action: Tensor, goal: Tensor) -> Tensor:
        """The network input ``[N, width]`` of ``obs [N, k]``, ``action [N]`` (or ``[N, n]``) and
        ``goal [N, g]``."""
        n = obs.shape[0]
        if obs.ndim != 2 or obs.shape[1] != len(self._classes):
            raise ValueError(
                f"obs must have shape [N, {len(self._classes)}], got {tuple(obs.shape)}"
            )
        if goal.shape != (n, len(self.goal_classes)):
            raise ValueError(
                f"goal must have shape [{n}, {len(self.goal_classes)}], got {tuple(goal.shape)}"
            )
        parts = []
        for j, classes in enumerate(self._classes):
            x = obs[:, j]
            parts.append(
                torch.nn.functional.one_hot(x.long(), classes).float()
                if classes
                else x[:, None].float()
            )
        if self.spec.action.is_discrete:
            parts.append(torch.nn.functional.one_hot(action.long(), self.spec.action.n).float())
        else:
            parts.append(action.reshape(n, -1).float())
        for i, classes in enumerate(self.goal_classes):
            g = goal[:, i]
            parts.append(
                torch.nn.functional.one_hot(g.long(), classes).float()
                if classes
                else g[:, None].float()
            )
        return torch.cat(parts, dim=1)

    def forward(self, obs: Tensor, action: Tensor, goal: Tensor) -> Tensor:
        """Predicted rewards ``[N]``."""
        return self.net(self.encode(obs, action, goal))[:, 0]

    def loss(self, obs: Tensor, action: Tensor, goal: Tensor, reward: Tensor) -> Tensor:
        """The L1 loss of Eq. 7, averaged over the batch."""
        return (self(obs, action, goal) - reward).abs().mean()
