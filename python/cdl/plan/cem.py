"""The batched cross-entropy method (CEM) of the paper's planner (Sec. 3.5, App. D.4,
Table 10), in Rust (:class:`CEM`, over ``cdl._core.CemCore``) and, as a reference of the same
algorithm, in torch (:class:`TorchCEM`).

``B`` independent problems share one planner. Each keeps a belief over the action sequence
``a_{t:t+L}``: ``N(mu[t], sigma[t]^2)`` for continuous actions (clipped to the action bounds;
from the unit normal, the paper, or a given mean and std) or ``Categorical(alpha[t])`` for
discrete ones (from uniform). One planning step is ``iterations`` (``N``) rounds of ask / tell:
:meth:`CEM.sample` draws ``J`` candidate sequences per problem, the caller scores them,
:meth:`CEM.tell` refits each belief to its top ``K`` candidates (ties to the lower candidate
index; the elites' mean and population std floored at ``min_std``, or their action
frequencies); :meth:`CEM.act` returns ``mu[0]`` (plus ``N(0, noise_std^2)``, clipped) or
``argmax alpha[0]`` (ties to the lower action; a uniformly random action with probability
``random_prob``) and moves the beliefs on: back to the initial belief (the paper), or shifted
by one step (``warm_start``). Every problem has its own stream seeded from ``(seed, index)``,
so results do not depend on the thread count or on how problems are split over planners
(``first_index``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cdl import _core
from cdl.spec import ActionSpec

__all__ = ["CEM", "CEMConfig", "TorchCEM"]


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """Sizes and rules of the CEM (defaults: the paper's chemical settings, Table 10)."""

    horizon: int = 3
    """Planning length ``L``."""
    candidates: int = 64
    """Candidate sequences ``J`` per problem and round."""
    elites: int = 32
    """Top candidates ``K`` the belief is refitted to."""
    iterations: int = 5
    """Rounds ``N`` of sample / score / refit per planning step."""
    init_mean: tuple[float, ...] | None = None
    """Initial mean of a continuous belief per action dimension (``None``: 0, the paper)."""
    init_std: tuple[float, ...] | None = None
    """Initial std of a continuous belief per action dimension (``None``: 1, the paper)."""
    min_std: float = 1e-6
    """Floor of a refitted std."""
    noise_std: float = 0.0
    """Exploration: std of the Gaussian noise added to a returned continuous action."""
    random_prob: float = 0.0
    """Exploration: probability of a uniformly random discrete action."""
    warm_start: bool = False
    """Shift the belief by one step between environment steps instead of resetting it."""

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field."""
        for name in ("horizon", "candidates", "elites", "iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.elites > self.candidates:
            raise ValueError(f"elites must be <= candidates = {self.candidates}, got {self.elites}")
        for name in ("min_std", "noise_std"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not 0 <= self.random_prob <= 1:
            raise ValueError(f"random_prob must be in [0, 1], got {self.random_prob}")


def _bounds(action: ActionSpec) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    low = np.full(action.n, action.low, dtype=np.float32)
    high = np.full(action.n, action.high, dtype=np.float32)
    return low, high


def _vector(name: str, value: tuple[float, ...] | None, n: int) -> npt.NDArray[np.float32] | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float32)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have one value per action dimension ({n}), got {arr.shape}")
    return arr


class CEM:
    """``num_problems`` CEM planning problems over actions of ``action`` (see the module
    docstring). The arrays returned by :meth:`sample` and :meth:`act` are the planner's own
    buffers, overwritten by the next call."""

    def __init__(
        self,
        action: ActionSpec,
        num_problems: int,
        config: CEMConfig | None = None,
        *,
        seed: int = 0,
        first_index: int = 0,
    ) -> None:
        if not isinstance(action, ActionSpec):
            raise TypeError(f"action must be a cdl.spec.ActionSpec, got {type(action).__name__}")
        self.config = config if config is not None else CEMConfig()
        self.config.validate()
        if isinstance(num_problems, bool) or not isinstance(num_problems, int) or num_problems < 1:
            raise ValueError(f"num_problems must be an integer >= 1, got {num_problems!r}")
        for name, value in (("seed", seed), ("first_index", first_index)):
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**64:
                raise ValueError(f"{name} must be an integer in [0, 2**64), got {value!r}")
        self.action = action
        self.num_problems = num_problems
        c = self.config
        b, j, h = num_problems, c.candidates, c.horizon
        if action.is_discrete:
            if c.init_mean is not None or c.init_std is not None:
                raise ValueError("init_mean / init_std apply to continuous actions only")
            self._core = _core.CemCore(
                action.n, None, None, h, j, c.elites, b, seed, first_index,
                None, None, c.min_std, c.noise_std, c.random_prob, c.warm_start,
            )  # fmt: skip
            self._candidates: npt.NDArray[Any] = np.zeros((b, j, h), dtype=np.int64)
            self._actions: npt.NDArray[Any] = np.zeros(b, dtype=np.int64)
        else:
            low, high = _bounds(action)
            self._core = _core.CemCore(
                None, low, high, h, j, c.elites, b, seed, first_index,
                _vector("init_mean", c.init_mean, action.n),
                _vector("init_std", c.init_std, action.n),
                c.min_std, c.noise_std, c.random_prob, c.warm_start,
            )  # fmt: skip
            self._candidates = np.zeros((b, j, h, action.n), dtype=np.float32)
            self._actions = np.zeros((b, action.n), dtype=np.float32)

    def sample(self) -> npt.NDArray[Any]:
        """``J`` candidate sequences per problem: int64 ``[B, J, L]`` or float32
        ``[B, J, L, n]``."""
        if self.action.is_discrete:
            self._core.sample_discrete(self._candidates)
        else:
            self._core.sample_continuous(self._candidates)
        return self._candidates

    def tell(self, returns: npt.ArrayLike) -> None:
        """Refit the beliefs to the top ``K`` candidates by ``returns`` (``[B, J]``, finite)."""
        arr = np.ascontiguousarray(returns, dtype=np.float32)
        shape = (self.num_problems, self.config.candidates)
        if arr.shape != shape:
            raise ValueError(f"returns must have shape {shape}, got {arr.shape}")
        self._core.tell(arr)

    def act(self) -> npt.NDArray[Any]:
        """The planned action of every problem (int64 ``[B]`` or float32 ``[B, n]``, with the
        exploration rules); the beliefs move on to the next environment step."""
        if self.action.is_discrete:
            self._core.act_discrete(self._actions)
        else:
            self._core.act_continuous(self._actions)
        return self._actions

    def reset(self, mask: npt.ArrayLike | None = None) -> None:
        """Reset the beliefs of the problems where ``mask`` (bool ``[B]``) is true (all with
        ``None``), e.g. after their episodes ended."""
        if mask is None:
            self._core.reset(None)
            return
        arr = np.ascontiguousarray(mask, dtype=np.bool_)
        if arr.shape != (self.num_problems,):
            raise ValueError(f"mask must have shape ({self.num_problems},), got {arr.shape}")
        self._core.reset(arr)

    def belief(self, index: int) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Problem ``index``'s belief: ``(mean, std)`` ``[L, n]`` each, or
        ``(probabilities [L, n], empty)``."""
        return self._core.belief(index)

    def optimize(self, score: Callable[[npt.NDArray[Any]], npt.ArrayLike]) -> npt.NDArray[Any]:
        """One planning step: ``iterations`` rounds of :meth:`sample`, ``score(candidates) ->
        returns [B, J]`` and :meth:`tell`, then :meth:`act`."""
        for _ in range(self.config.iterations):
            self.tell(score(self.sample()))
        return self.act()


class TorchCEM:
    """The same algorithm in batched torch (a reference and a baseline for ``cdl bench plan``):
    sampling from one ``torch.Generator``, elites by ``torch.topk``. It draws other random
    numbers than :class:`CEM`, so the two agree in distribution, not candidate for candidate."""

    def __init__(
        self,
        action: ActionSpec,
        num_problems: int,
        config: CEMConfig | None = None,
        *,
        seed: int = 0,
    ) -> None:
        self.config = config if config is not None else CEMConfig()
        self.config.validate()
        if self.config.warm_start:
            raise ValueError("TorchCEM has no warm start (use CEM)")
        self.action = action
        self.num_problems = num_problems
        self.gen = torch.Generator().manual_seed(seed)
        c = self.config
        if not action.is_discrete:
            low, high = _bounds(action)
            self.low, self.high = torch.from_numpy(low), torch.from_numpy(high)
            mean = _vector("init_mean", c.init_mean, action.n)
            std = _vector("init_std", c.init_std, action.n)
            self.init_mean = torch.zeros(action.n) if mean is None else torch.from_numpy(mean)
            self.init_std = torch.ones(action.n) if std is None else torch.from_numpy(std)
        self.reset()

    def reset(self) -> None:
        b, h, n = self.num_problems, self.config.horizon, self.action.n
        if self.action.is_discrete:
            self.probs = torch.full((b, h, n), 1.0 / n)
        else:
            self.mean = self.init_mean.expand(b, h, n).clone()
            self.std = self.init_std.expand(b, h, n).clone()

    def sample(self) -> torch.Tensor:
        b, j, h, n = self.num_problems, self.config.candidates, self.config.horizon, self.action.n
        if self.action.is_discrete:
            flat = self.probs.reshape(b * h, n)
            draws = torch.multinomial(flat, j, replacement=True, generator=self.gen)
            self.candidates = draws.reshape(b, h, j).transpose(1, 2)
        else:
            z = torch.randn((b, j, h, n), generator=self.gen)
            x = self.mean[:, None] + self.std[:, None] * z
            self.candidates = torch.minimum(torch.maximum(x, self.low), self.high)
        return self.candidates

    def tell(self, returns: torch.Tensor) -> None:
        k = self.config.elites
        idx = torch.topk(returns, k, dim=1).indices  # [B, K]
        if self.action.is_discrete:
            h = self.config.horizon
            elites = torch.gather(self.candidates, 1, idx[:, :, None].expand(-1, -1, h))
            counts = torch.zeros_like(self.probs)
            counts.scatter_add_(2, elites.transpose(1, 2), torch.ones(elites.shape).transpose(1, 2))
            self.probs = counts / k
        else:
            shape = (-1, -1, *self.candidates.shape[2:])
            elites = torch.gather(self.candidates, 1, idx[:, :, None, None].expand(shape))
            self.mean = elites.mean(dim=1)
            self.std = elites.std(dim=1, unbiased=False).clamp_min(self.config.min_std)

    def act(self) -> torch.Tensor:
        c = self.config
        if self.action.is_discrete:
            out = self.probs[:, 0].argmax(dim=1)
            if c.random_prob > 0:
                flip = torch.rand(self.num_problems, generator=self.gen) < c.random_prob
                rand = torch.randint(self.action.n, (self.num_problems,), generator=self.gen)
                out = torch.where(flip, rand, out)
        else:
            out = self.mean[:, 0]
            if c.noise_std > 0:
                out = out + c.noise_std * torch.randn(out.shape, generator=self.gen)
            out = torch.minimum(torch.maximum(out, self.low), self.high)
        self.reset()
        return out
