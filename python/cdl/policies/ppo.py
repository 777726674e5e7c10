"""A small PPO with GAE (Schulman et al. 2017, 2016) and the chemical collection agent.

The settings are the paper's App. C.3 / Table 7 (:class:`PPOConfig`): Adam with learning rate
1e-4, minibatches of 32, discount 0.95, GAE lambda 0.98, ratio clip 0.1, entropy weight 0.2,
a [128, 128] critic and [64, 64] actor heads. One update (:func:`ppo_update`) takes a rollout,
computes GAE advantages (:func:`gae`), normalises them, and runs ``epochs`` passes of random
minibatches: the critic on every step of the rollout, the actor (clipped surrogate minus the
entropy bonus) on the steps of ``actor_mask`` only (every step for the chemical agent; the steps
where a skill is chosen for the manipulation agent, the HiPPO rule, :mod:`cdl.policies.hippo`).

:class:`FactorisedAgent` is the chemical agent: the action (an intervention ``a = k * C + c``)
is a factorised categorical, an object net ``p(k | s)`` and a colour net ``p(c | s, k)``; the
critic is ``V(s)``. States enter as one-hot categorical variables and raw continuous ones
(:func:`state_features`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
from torch import Tensor, nn

from cdl.spec import VariableSpec

__all__ = [
    "Agent",
    "FactorisedAgent",
    "PPOConfig",
    "Rollout",
    "gae",
    "mlp",
    "ppo_update",
    "state_features",
]


@dataclasses.dataclass
class PPOConfig:
    """PPO settings (defaults: the paper's App. C.3, Table 7)."""

    lr: float = 1e-4
    batch_size: int = 32
    discount: float = 0.95
    gae_lambda: float = 0.98
    clip: float = 0.1
    entropy: float = 0.2
    critic_hidden: tuple[int, ...] = (128, 128)
    actor_hidden: tuple[int, ...] = (64, 64)
    epochs: int = 1
    """Passes over the rollout per update (the release: one, of random minibatches)."""

    def validate(self) -> None:
        """Raise a ValueError naming the first bad field."""
        checks = {
            "lr": self.lr > 0,
            "batch_size": self.batch_size >= 1,
            "discount": 0 <= self.discount <= 1,
            "gae_lambda": 0 <= self.gae_lambda <= 1,
            "clip": self.clip > 0,
            "entropy": self.entropy >= 0,
            "epochs": self.epochs >= 1,
            "critic_hidden": all(int(w) >= 1 for w in self.critic_hidden),
            "actor_hidden": all(int(w) >= 1 for w in self.actor_hidden),
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name} is out of range: {getattr(self, name)!r}")


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """``Linear -> ReLU`` per hidden width, then a linear output layer."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, int(width)), nn.ReLU()]
        in_dim = int(width)
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def state_features(spec: VariableSpec, obs: Tensor) -> Tensor:
    """``[B, F]`` policy inputs of ``obs [B, d]``: one-hot categorical variables, raw continuous
    ones, in state order (one scatter for the one-hot entries)."""
    starts, categorical, width = _layout(spec)
    out = obs.new_zeros(obs.shape[0], width)
    out[:, starts[~categorical]] = obs[:, ~categorical]
    hot = starts[categorical] + obs[:, categorical].long()
    out.scatter_(1, hot, 1.0)
    return out


def _layout(spec: VariableSpec) -> tuple[Tensor, Tensor, int]:
    """Where each variable's features start, which are categorical, and the width."""
    sizes = [v.num_classes if v.is_categorical else 1 for v in spec.state]
    starts = torch.tensor([0, *sizes[:-1]]).cumsum(0)
    categorical = torch.tensor([v.is_categorical for v in spec.state], dtype=torch.bool)
    return starts, categorical, sum(sizes)


def gae(
    rewards: Tensor, values: Tensor, next_values: Tensor, dones: Tensor, discount: float, lam: float
) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimates and returns of ``[T, B]`` rollouts (time first).

    ``next_values[t]`` is ``V(s_{t+1})``; ``dones[t]`` (float, 1 at a terminal state) cuts the
    bootstrap and the recursion. A truncated episode passes ``dones = 0`` at its last step and
    the value of its last state as ``next_values``: it is bootstrapped, not terminal.
    """
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        live = 1.0 - dones[t]
        delta = rewards[t] + discount * live * next_values[t] - values[t]
        running = delta + discount * lam * live * running
        advantages[t] = running
    return advantages, advantages + values


@dataclasses.dataclass
class Rollout:
    """Flat steps for one PPO update (``N`` rows each)."""

    actor_inputs: dict[str, Tensor]
    """What :meth:`Agent.log_prob_entropy` reads (state and the choices made)."""
    critic_inputs: Tensor
    old_log_prob: Tensor
    advantages: Tensor
    returns: Tensor
    actor_mask: Tensor
    """Bool ``[N]``: the steps whose choice the actor's loss counts."""


class Agent(Protocol):
    """What :func:`ppo_update` needs of an agent."""

    @property
    def actor(self) -> nn.Module: ...

    @property
    def critic(self) -> nn.Module: ...

    def log_prob_entropy(self, inputs: dict[str, Tensor]) -> tuple[Tensor, Tensor]: ...

    def value(self, critic_inputs: Tensor) -> Tensor: ...


def _minibatches(n: int, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Random minibatches over ``n`` rows: one pass, ``max(1, n // batch_size)`` batches drawn
    with replacement (the release's sampling)."""
    return [rng.integers(0, n, size=batch_size) for _ in range(max(1, n // batch_size))]


def ppo_update(
    agent: Agent,
    optimizers: tuple[torch.optim.Optimizer, torch.optim.Optimizer],
    config: PPOConfig,
    rollout: Rollout,
    rng: np.random.Generator,
) -> dict[str, float]:
    """One PPO update (module docstring); ``optimizers`` are the actor's and the critic's.
    Returns the mean losses and the entropy."""
    actor_opt, critic_opt = optimizers
    adv = rollout.advantages
    adv = (adv - adv.mean()) / (adv.std(unbiased=False) + 1e-5)
    critic_losses, actor_losses, entropies = [], [], []
    chosen = np.flatnonzero(rollout.actor_mask.numpy())
    for _ in range(config.epochs):
        for idx in _minibatches(len(adv), config.batch_size, rng):
            rows = torch.from_numpy(idx)
            value = agent.value(rollout.critic_inputs[rows])
            loss = 0.5 * (value - rollout.returns[rows]).pow(2).mean()
            critic_opt.zero_grad(set_to_none=True)
            loss.backward()
            critic_opt.step()
            critic_losses.append(loss.item())
        if chosen.size == 0:
            continue
        for idx in _minibatches(chosen.size, config.batch_size, rng):
            rows = torch.from_numpy(chosen[idx])
            inputs = {k: v[rows] for k, v in rollout.actor_inputs.items()}
            log_prob, entropy = agent.log_prob_entropy(inputs)
            ratio = (log_prob - rollout.old_log_prob[rows]).exp()
            a = adv[rows]
            surrogate = torch.min(a * ratio, a * ratio.clamp(1 - config.clip, 1 + config.clip))
            loss = -surrogate.mean() - config.entropy * entropy.mean()
            actor_opt.zero_grad(set_to_none=True)
            loss.backward()
            actor_opt.step()
            actor_losses.append(loss.item())
            entropies.append(entropy.mean().item())
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    return {
        "critic_loss": mean(critic_losses),
        "actor_loss": mean(actor_losses),
        "entropy": mean(entropies),
    }


class FactorisedAgent(nn.Module):
    """The chemical agent (module docstring): ``p(k | s) p(c | s, k)`` and ``V(s)``.

    Args:
        spec: the env's variables (the policy's input).
        num_objects: ``N``, the first factor of the action ``a = k * C + c``.
        num_colors: ``C``.
        config: the PPO settings (network widths).
    """

    def __init__(
        self, spec: VariableSpec, num_objects: int, num_colors: int, config: PPOConfig
    ) -> None:
        super().__init__()
        if num_objects * num_colors != spec.action.n or not spec.action.is_discrete:
            raise ValueError(
                f"num_objects * num_colors ({num_objects} * {num_colors}) must equal the env's "
                f"discrete action count {spec.action.n}"
            )
        self.spec = spec
        self.num_objects, self.num_colors = int(num_objects), int(num_colors)
        width = _layout(spec)[2]
        self.object_net = mlp(width, config.actor_hidden, self.num_objects)
        self.color_net = mlp(width + self.num_objects, config.actor_hidden, self.num_colors)
        self.actor = nn.ModuleList([self.object_net, self.color_net])
        self.critic = mlp(width, config.critic_hidden, 1)

    def _dists(
        self, obs: Tensor, obj: Tensor | None
    ) -> tuple[torch.distributions.Categorical, Tensor, Tensor]:
        x = state_features(self.spec, obs)
        obj_dist = torch.distributions.Categorical(logits=self.object_net(x), validate_args=False)
        if obj is None:
            obj = obj_dist.sample()
        onehot = nn.functional.one_hot(obj, self.num_objects).to(x.dtype)
        color_logits = self.color_net(torch.cat([x, onehot], dim=1))
        return obj_dist, obj, color_logits

    @torch.no_grad()
    def act(self, obs: Tensor) -> tuple[Tensor, dict[str, Tensor], Tensor]:
        """Sample ``(actions [B], choices, log_prob [B])`` (torch's generator); ``choices``
        holds ``obj`` and ``color``."""
        obj_dist, obj, color_logits = self._dists(obs, None)
        color_dist = torch.distributions.Categorical(logits=color_logits, validate_args=False)
        color = color_dist.sample()
        log_prob = obj_dist.log_prob(obj) + color_dist.log_prob(color)
        return obj * self.num_colors + color, {"obj": obj, "color": color}, log_prob

    def log_prob_entropy(self, inputs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Log-probability and entropy (object's plus the chosen object's colour's) of the
        recorded choices."""
        obj_dist, obj, color_logits = self._dists(inputs["obs"], inputs["obj"])
        color_dist = torch.distributions.Categorical(logits=color_logits, validate_args=False)
        log_prob = obj_dist.log_prob(obj) + color_dist.log_prob(inputs["color"])
        return log_prob, obj_dist.entropy() + color_dist.entropy()

    def value(self, critic_inputs: Tensor) -> Tensor:
        """``V(s)`` of states ``[B, d]``."""
        return self.critic(state_features(self.spec, critic_inputs))[:, 0]
