"""Planning with the CEM: over a learned dynamics model and reward (:func:`plan`), or over the
true simulator (:class:`SimulatorPlanner`), the ceiling every learned agent is compared with.

A candidate sequence ``a_{t:t+L}`` from state ``s_t`` scores ``sum_k r(s_{t+k}, a_{t+k},
s_{t+k+1}, g)``: with a model, ``s_{t+k}`` are its predictions (:meth:`rollout`); with the
simulator, ``B x J`` copies of the environment are put into the states and stepped in Rust, and
the environment's own reward is summed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from cdl.plan.cem import CEM, CEMConfig

__all__ = ["Reward", "SimulatorPlanner", "plan", "score_with_model"]

Reward = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]
"""``reward(obs [N, d], action [N] or [N, n], next_obs [N, d], goal [N, g]) -> [N]``."""


def score_with_model(
    model: Any, reward: Reward, obs: Tensor, goal: Tensor, candidates: npt.NDArray[Any]
) -> npt.NDArray[np.float32]:
    """Returns ``[B, J]`` of the candidates ``[B, J, L(, n)]`` from the states ``obs [B, d]``
    with goals ``goal [B, g]`` under ``model.rollout`` (a dynamics model, or an abstract one on
    abstract states)."""
    b, j, h = candidates.shape[:3]
    actions = torch.from_numpy(candidates).reshape(b * j, h, *candidates.shape[3:])
    start = obs.repeat_interleave(j, dim=0)
    with torch.no_grad():
        states = model.rollout(start, actions)  # [B J, L, d]
        before = torch.cat([start[:, None], states[:, :-1]], dim=1)
        goals = goal.repeat_interleave(j * h, dim=0)
        flat = reward(
            before.reshape(b * j * h, -1),
            actions.reshape(b * j * h, *candidates.shape[3:]),
            states.reshape(b * j * h, -1),
            goals,
        )
    return flat.reshape(b, j, h).sum(dim=2).to(torch.float32).numpy()


def plan(
    model: Any,
    reward: Reward,
    obs: Tensor,
    goal: Tensor,
    cem: CEM,
) -> npt.NDArray[Any]:
    """One planning step of ``cem`` (its ``B`` problems: ``obs [B, d]``, ``goal [B, g]``) with
    the learned ``model`` and ``reward``: the action of every problem."""
    if obs.ndim != 2 or obs.shape[0] != cem.num_problems:
        raise ValueError(
            f"obs must have shape [{cem.num_problems}, d] (one state per problem), "
            f"got {tuple(obs.shape)}"
        )
    if goal.shape[0] != cem.num_problems:
        raise ValueError(f"goal must have {cem.num_problems} rows, got {tuple(goal.shape)}")
    return cem.optimize(lambda cand: score_with_model(model, reward, obs, goal, cand))


class SimulatorPlanner:
    """CEM over the true simulator of a batched ``env`` (a family with
    :attr:`~cdl.envs.EnvFamily.simulator`: chemical, physical): for each of the env's ``B``
    problems, ``J`` copies are put into its state and goal and stepped ``L`` times with the
    candidates, and the env's rewards are summed.

    ``config`` defaults to the family's Table 10 settings (``family.planner``). The copies draw
    their own randomness from ``seed``; the planner's, from ``seed`` too (its stream per
    problem)."""

    def __init__(
        self,
        env: Any,
        family: Any,
        config: CEMConfig | None = None,
        *,
        seed: int = 0,
    ) -> None:
        if family.simulator is None:
            raise ValueError(f"env {family.name!r} has no simulator copies for planning")
        self.config = config if config is not None else CEMConfig(**dict(family.planner))
        self.env = env
        self.cem = CEM(env.variables.action, env.num_envs, self.config, seed=seed)
        j = self.config.candidates
        self.copies = family.simulator(env, env.num_envs * j, seed)
        self.simulated_steps = 0
        """Candidate-steps simulated so far (one copy stepped once)."""

    def score(self, obs: npt.NDArray[Any], goal: npt.NDArray[Any], candidates: Any) -> Any:
        """Summed env rewards ``[B, J]`` of ``candidates`` from ``obs`` with ``goal`` (each
        ``[B, ...]``, or already repeated ``J`` times per problem: ``[B J, ...]``)."""
        b, j, h = candidates.shape[:3]
        if len(obs) != b * j:
            obs, goal = np.repeat(obs, j, axis=0), np.repeat(goal, j, axis=0)
        self.copies.set_state(obs)
        self.copies.set_goal(goal)
        total = np.zeros(b * j, dtype=np.float64)
        flat = candidates.reshape(b * j, h, *candidates.shape[3:])
        for t in range(h):
            _, reward, _, _, _ = self.copies.step(np.ascontiguousarray(flat[:, t]))
            total += reward
        self.simulated_steps += b * j * h
        return total.reshape(b, j)

    def act(self, obs: npt.ArrayLike | None = None, goal: npt.ArrayLike | None = None) -> Any:
        """The planned action of every env for the current step (from ``obs`` and ``goal``,
        default: the env's current observation and goal)."""
        o = np.asarray(self.env.observation() if obs is None else obs, dtype=np.float32)
        g = np.asarray(self.env.goal if goal is None else goal)
        j = self.config.candidates
        o, g = np.repeat(o, j, axis=0), np.repeat(g, j, axis=0)
        return self.cem.optimize(lambda cand: self.score(o, g, cand)).copy()
