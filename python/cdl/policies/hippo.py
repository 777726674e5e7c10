"""The manipulation collection agent over scripted skills (paper App. C.3, Table 7; HiPPO, Li et
al. 2020).

The actor makes one choice per *skill*, the dynamics are learned on the *atomic* actions the
skill emits (:mod:`cdl.envs.manipulation.skills`):

* skill-selection net ``p(k | s)`` over the six skills (reach, grasp, lift, push, open, atomic);
* object-selection net ``p(o | s, k)`` over the three cubes and a free point (push: the cubes
  only; lift, open and atomic choose none);
* skill-parameter net ``N(mu(s, k, o), sigma)``: an unbounded Gaussian ``u`` (one learned global
  log std per dimension, as the release's ``if_use_global_action_std``), squashed into each
  parameter's range by ``low + (high - low) (tanh(u) + 1) / 2``; a skill reads its first
  ``SKILL_PARAMS[k]`` dimensions (points: 3, push offsets: 6, an atomic action: 4);
* critic ``V(s, a)`` on the state and the atomic action ([128, 128]).

The HiPPO rule: PPO's actor loss counts only the steps where a skill was chosen (the log
probability of the choice made there), while the critic is trained on every atomic step, and
advantages come from GAE over the atomic steps (:func:`cdl.policies.ppo.ppo_update` with
``actor_mask``). The log probability and entropy sum the three factors (the object and
parameter factors only where the skill uses them).

The agent reads the 23-variable layout of the manipulation scene (eef 3, gripper 2, six objects
x 3) and takes the skills from a module with that interface (``skills=``; default the robosuite
scene's, imported when the first agent is built, so importing this module does not import
robosuite): any env with the same layout and skills works.
"""

from __future__ import annotations

import types
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from cdl.policies.ppo import PPOConfig, mlp

__all__ = ["SKILL_PARAMS", "STATE_DIM", "HiPPOAgent", "SkillRunner"]

STATE_DIM = 23
"""The manipulation layout: eef (3), gripper (2), mov, unm, rand, mkr1-3 positions (6 x 3)."""
SKILL_ORDER = ("reach", "grasp", "lift", "push", "open", "atomic")
SKILL_PARAMS = {"reach": 3, "grasp": 3, "lift": 3, "push": 6, "open": 0, "atomic": 4}
"""Parameter dimensions each skill reads (a point, two push offsets, an atomic action)."""
TARGETS = 4
"""Object choices: the three cubes (state order) and a free point."""
OBJECT_SKILLS = {"reach": TARGETS, "grasp": TARGETS, "push": 3}
"""Skills that choose an object, and among how many of the :data:`TARGETS`."""
PARAM_DIM = max(SKILL_PARAMS.values())


def _default_skills() -> types.ModuleType:
    from cdl.envs.manipulation import skills

    return skills


class HiPPOAgent(nn.Module):
    """The module docstring's actor (three nets) and critic.

    Args:
        config: PPO settings (``actor_hidden`` for the three actor nets, ``critic_hidden``).
        skills: the skills module (default :mod:`cdl.envs.manipulation.skills`).
    """

    _obj_mask: Tensor
    _param_mask: Tensor

    def __init__(self, config: PPOConfig, skills: types.ModuleType | None = None) -> None:
        super().__init__()
        self.skills = skills if skills is not None else _default_skills()
        if tuple(self.skills.SKILLS) != SKILL_ORDER:
            raise ValueError(f"skills.SKILLS must be {SKILL_ORDER}, got {self.skills.SKILLS}")
        k, hidden = len(SKILL_ORDER), config.actor_hidden
        self.skill_net = mlp(STATE_DIM, hidden, k)
        self.object_net = mlp(STATE_DIM + k, hidden, TARGETS)
        self.param_net = mlp(STATE_DIM + k + TARGETS, hidden, PARAM_DIM)
        self.log_std = nn.Parameter(torch.zeros(PARAM_DIM))
        self.actor = nn.ModuleList([self.skill_net, self.object_net, self.param_net])
        self.actor.register_parameter("log_std", self.log_std)
        self.critic = mlp(STATE_DIM + 4, config.critic_hidden, 1)
        obj_mask = torch.zeros(k, TARGETS, dtype=torch.bool)
        param_mask = torch.zeros(k, PARAM_DIM, dtype=torch.bool)
        for i, name in enumerate(SKILL_ORDER):
            obj_mask[i, : OBJECT_SKILLS.get(name, 0)] = True
            param_mask[i, : SKILL_PARAMS[name]] = True
        self.register_buffer("_obj_mask", obj_mask, persistent=False)
        self.register_buffer("_param_mask", param_mask, persistent=False)

    def _heads(
        self, obs: Tensor, skill: Tensor | None, obj: Tensor | None
    ) -> tuple[Any, Tensor, Any, Tensor, Any]:
        skill_dist = torch.distributions.Categorical(logits=self.skill_net(obs))
        skill = skill_dist.sample() if skill is None else skill
        k1 = nn.functional.one_hot(skill, len(SKILL_ORDER)).to(obs.dtype)
        logits = self.object_net(torch.cat([obs, k1], dim=1))
        allowed = self._obj_mask[skill]
        # Skills without an object get a dummy uniform choice (never counted).
        logits = torch.where(allowed | ~allowed.any(1, keepdim=True), logits, -1e9)
        obj_dist = torch.distributions.Categorical(logits=logits)
        obj = obj_dist.sample() if obj is None else obj
        o1 = nn.functional.one_hot(obj, TARGETS).to(obs.dtype)
        mean = self.param_net(torch.cat([obs, k1, o1], dim=1))
        param_dist = torch.distributions.Normal(mean, self.log_std.clamp(-10, 2).exp())
        return skill_dist, skill, obj_dist, obj, param_dist

    def _log_prob_entropy(
        self,
        skill_dist: Any,
        skill: Tensor,
        obj_dist: Any,
        obj: Tensor,
        param_dist: Any,
        u: Tensor,
    ) -> tuple[Tensor, Tensor]:
        uses_obj = self._obj_mask[skill].any(1).to(u.dtype)
        pmask = self._param_mask[skill].to(u.dtype)
        log_prob = (
            skill_dist.log_prob(skill)
            + uses_obj * obj_dist.log_prob(obj)
            + (pmask * param_dist.log_prob(u)).sum(1)
        )
        entropy = (
            skill_dist.entropy()
            + uses_obj * obj_dist.entropy()
            + (pmask * param_dist.entropy()).sum(1)
        )
        return log_prob, entropy

    @torch.no_grad()
    def choose(self, obs: Tensor) -> tuple[dict[str, Tensor], Tensor]:
        """Sample ``(choices, log_prob)`` for states ``[B, 23]`` (torch's generator);
        ``choices`` holds ``skill``, ``obj`` and ``u`` (``[B, PARAM_DIM]``)."""
        skill_dist, skill, obj_dist, obj, param_dist = self._heads(obs, None, None)
        u = param_dist.sample()
        log_prob, _ = self._log_prob_entropy(skill_dist, skill, obj_dist, obj, param_dist, u)
        return {"skill": skill, "obj": obj, "u": u}, log_prob

    def log_prob_entropy(self, inputs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Log probability and entropy of recorded choices (``obs``, ``skill``, ``obj``,
        ``u``)."""
        skill_dist, skill, obj_dist, obj, param_dist = self._heads(
            inputs["obs"], inputs["skill"], inputs["obj"]
        )
        return self._log_prob_entropy(skill_dist, skill, obj_dist, obj, param_dist, inputs["u"])

    def value(self, critic_inputs: Tensor) -> Tensor:
        """``V(s, a)`` of ``[B, 23 + 4]`` state-action rows."""
        return self.critic(critic_inputs)[:, 0]

    def build_skill(self, skill: int, obj: int, u: npt.NDArray[np.floating]) -> Any:
        """The skill object of one choice (parameters squashed into their ranges)."""
        sk = self.skills
        name = SKILL_ORDER[skill]
        unit = (np.tanh(np.asarray(u, dtype=np.float64)) + 1.0) / 2.0  # [0, 1]
        low, high = np.asarray(sk.POINT_LOW), np.asarray(sk.POINT_HIGH)
        point = low + (high - low) * unit[:3]
        cube = obj if obj < TARGETS - 1 else None
        if name == "reach":
            return sk.Reach(target=None if cube is not None else point, obj=cube)
        if name == "grasp":
            return sk.Grasp(target=None if cube is not None else point, obj=cube)
        if name == "lift":
            return sk.Lift(point)
        if name == "push":
            offset = np.asarray(sk.PUSH_OFFSET)
            lo = np.array([-offset[0], -offset[1], 0.0])
            delta = lo + (offset - lo) * unit[:3]
            big = lo + (offset - lo) * unit[3:6]
            return sk.Push(min(obj, 2), delta, big)
        if name == "open":
            return sk.Open()
        return sk.Atomic(2.0 * unit[:4] - 1.0)


class SkillRunner:
    """Runs the agent's skills in ``B`` envs: :meth:`act` returns the atomic actions of one
    step and, per env, whether a new skill was chosen at this step (the steps the actor's loss
    counts), with the choice and its log probability."""

    def __init__(self, agent: HiPPOAgent, num_envs: int) -> None:
        self.agent = agent
        self.running: list[Any] = [None] * num_envs

    def reset(self) -> None:
        """Forget the running skills (at every episode start)."""
        self.running = [None] * len(self.running)

    def act(
        self, obs: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_], dict[str, Tensor], Tensor]:
        """``(actions [B, 4], chosen [B], choices, log_prob [B])``; ``choices`` and
        ``log_prob`` are the fresh samples of every env (meaningful where ``chosen``)."""
        b = len(self.running)
        actions = np.zeros((b, 4), dtype=np.float32)
        chosen = np.zeros(b, dtype=bool)
        choices, log_prob = self.agent.choose(torch.from_numpy(np.asarray(obs, np.float32)))
        for i in range(b):
            for _ in range(2):  # a fresh skill always emits an action (its first step)
                if self.running[i] is None:
                    self.running[i] = self.agent.build_skill(
                        int(choices["skill"][i]), int(choices["obj"][i]), choices["u"][i].numpy()
                    )
                    chosen[i] = True
                action = self.running[i].act(obs[i])
                if action is not None:
                    actions[i] = action
                    break
                self.running[i] = None
            else:  # a skill that ends at once (already at its target): hold still
                self.running[i] = None
        return actions, chosen, choices, log_prob
