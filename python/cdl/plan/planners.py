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
    model: Any,
    reward: Reward,
    obs: Tensor,
    goal: Tensor,
    candidates: npt.NDArray[Any],
    *,
    unique: bool = True,
) -> npt.NDArray[np.float32]:
    """Returns ``[B, J]`` of the candidates ``[B, J, L(, n)]`` from the states ``obs [B, d]``
    with goals ``goal [B, g]`` under ``model.rollout`` (a dynamics model, or an abstract one on
    abstract states).

    With ``unique`` (the default) and discrete actions, a sequence drawn more than once for a
    problem is rolled out once: the CEM draws ``J`` sequences from a categorical belief, so
    short horizons and concentrated beliefs repeat many (physical, ``L = 1``: at most 25
    distinct of ``J = 128``). A model whose ``rollout`` is its one-step ``predict`` applied
    step by step (``model.stepwise_rollout``: every :class:`~cdl.models.DynamicsModel` and
    abstract CDL) is stepped once per distinct prefix: sequences that share their first ``k``
    actions share their first ``k`` predictions. The model is deterministic, so the scores
    equal those of every row rolled out (to float rounding of the differently sized
    batches)."""
    b, j, h = candidates.shape[:3]
    act_shape = candidates.shape[3:]
    problem = np.repeat(np.arange(b), j)
    flat = candidates.reshape(b * j, h, *act_shape)
    inverse = None
    if unique and candidates.dtype.kind in "iu" and not act_shape:
        keys = np.concatenate([problem[:, None], flat.reshape(b * j, h)], axis=1)
        if getattr(model, "stepwise_rollout", False):
            return _score_by_prefix(model, reward, obs, goal, keys).reshape(b, j)
        rows, inverse = np.unique(keys, axis=0, return_inverse=True)
        problem, flat = rows[:, 0], np.ascontiguousarray(rows[:, 1:], dtype=candidates.dtype)
    index = torch.from_numpy(problem)
    actions = torch.from_numpy(flat)
    start = obs[index]
    n = len(problem)
    with torch.no_grad():
        states = model.rollout(start, actions)  # [rows, L, d]
        before = torch.cat([start[:, None], states[:, :-1]], dim=1)
        scores = reward(
            before.reshape(n * h, -1),
            actions.reshape(n * h, *act_shape),
            states.reshape(n * h, -1),
            goal[index].repeat_interleave(h, dim=0),
        )
    totals = scores.reshape(n, h).sum(dim=1).to(torch.float32).cpu().numpy()
    if inverse is not None:
        totals = totals[inverse.reshape(-1)]
    return totals.reshape(b, j)


def _score_by_prefix(
    model: Any, reward: Reward, obs: Tensor, goal: Tensor, keys: npt.NDArray[Any]
) -> npt.NDArray[np.float32]:
    """Summed rewards ``[M]`` of the rows ``keys [M, 1 + L]`` (the problem, then the discrete
    action sequence), stepping ``model.predict`` once per distinct prefix."""
    total: Tensor | None = None
    problem = keys[:, 0]
    states, state_of_row = obs, problem  # before step 0: each problem's own state
    n_actions = int(keys[:, 1:].max()) + 1
    with torch.no_grad():
        for t in range(keys.shape[1] - 1):
            # A prefix is (the prefix before it, this action): one int64 key below M x actions.
            key = state_of_row * n_actions + keys[:, t + 1]
            _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
            inverse = inverse.reshape(-1)
            before = states[torch.from_numpy(state_of_row[first])]
            action = torch.from_numpy(np.ascontiguousarray(keys[first, t + 1]))
            after = model.predict(before, action)
            step = reward(before, action, after, goal[torch.from_numpy(problem[first])])
            step = step[torch.from_numpy(inverse)]
            total = step if total is None else total + step
            states, state_of_row = after, inverse
    assert total is not None
    return total.to(torch.float32).cpu().numpy()


def plan(
    model: Any,
    reward: Reward,
    obs: Tensor,
    goal: Tensor,
    cem: CEM,
    *,
    unique: bool = True,
) -> npt.NDArray[Any]:
    """One planning step of ``cem`` (its ``B`` problems: ``obs [B, d]``, ``goal [B, g]``) with
    the learned ``model`` and ``reward``: the action of every problem. ``unique``: roll out
    each distinct candidate of a problem once (:func:`score_with_model`)."""
    if obs.ndim != 2 or obs.shape[0] != cem.num_problems:
        raise ValueError(
            f"obs must have shape [{cem.num_problems}, d] (one state per problem), "
            f"got {tuple(obs.shape)}"
        )
    if goal.shape[0] != cem.num_problems:
        raise ValueError(f"goal must have {cem.num_problems} rows, got {tuple(goal.shape)}")
    return cem.optimize(
        lambda cand: score_with_model(model, reward, obs, goal, cand, unique=unique)
    )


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
