"""Downstream manipulation tasks of App. D.4: Reach, Lift and Stack rewards with goal sampling.

All functions are vectorised over a batch of 23-variable states ``[B, 23]`` (table frame, see
:mod:`cdl.envs.manipulation.env`) and goals ``[B, 3]``; ``L1`` is the L1 norm.

* **Reach**: ``r = 1 - tanh(10 * L1(eef, g))``. The paper prints ``tanh(10 * L1)``, which would
  reward distance; the authors' release uses ``1 - tanh``, which rewards closeness.
* **Lift**: ``0.3 + 0.5 * (1 - L1(mov, g) / 1.2)`` while ``mov`` is grasped, otherwise
  ``0.1 * (1 - L1(eef, mov) / 1.2) * [gripper is open]``.
* **Push** (no paper counterpart; added for the table-top scene): ``1 - tanh(10 * L1(mov, g))``
  with the goal on the table, like Reach's shaping for ``mov`` instead of the end-effector.
* **Stack**: ``0.35 + 1.0 * (1 - L1(mov, g) / 1.2)`` while ``mov`` is grasped, ``2.0`` when
  ``mov`` rests (not grasped) on top of ``unm``, otherwise the Lift shaping term. The goal is the
  resting position on top of ``unm``; since ``unm`` never moves, "on top" is read from the goal
  (the reward reads ``eef``, the fingers and ``mov`` only).

Predicates (functions of the state only): ``mov`` is *grasped* when the end-effector is within
``GRASP_DISTANCE`` of its centre and the fingers are closed past ``GRASP_OPENING``; the gripper
is *open* when the finger opening (left minus right finger joint) exceeds ``OPEN_OPENING``.

Goals: Reach uniform in the end-effector box (no lower than a cube's centre); Lift ``x, y``
uniform in the object range and ``z`` uniform in ``[LIFT_MIN_HEIGHT, 0.2]``; Push ``x, y``
uniform in the object range on the table; Stack on top of ``unm``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from cdl.envs.manipulation.layout import CUBE_HALF_SIZE, EEF_HIGH, OBJECT_HIGH, OBJECT_LOW
from cdl.envs.manipulation.skills import (
    CLOSED,
    HOVER,
    OPEN,
    POINT_HIGH,
    POINT_LOW,
    Grasp,
    Lift,
    Open,
    Reach,
    Skill,
)

__all__ = [
    "READS",
    "TASKS",
    "ScriptedTaskPolicy",
    "check_env_arguments",
    "gripper_open",
    "mov_grasped",
    "mov_on_unm",
    "pop_ood_marker_std",
    "reward",
    "sample_goal",
    "torch_reward",
]

TASKS = ("reach", "lift", "stack", "push")
GRASP_DISTANCE = 0.02
GRASP_OPENING = 0.01
OPEN_OPENING = 0.015
LIFT_MIN_HEIGHT = 0.1
STACK_TOLERANCE = 0.01

EEF, MOV, UNM = slice(0, 3), slice(5, 8), slice(8, 11)
READS: dict[str, tuple[int, ...]] = {
    "reach": (0, 1, 2),
    "push": tuple(range(8)),
    "lift": tuple(range(8)),
    "stack": tuple(range(8)),
}
"""The state variables each task's reward reads: a prefix of the state (eef; or eef, gripper
and mov)."""


def check_env_arguments(num_envs: object, horizon: object, task: object, seed: object) -> None:
    """The argument checks both table-top scenes' envs (robosuite and rapier) share: one
    ``TypeError`` / ``ValueError`` naming the argument."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)):
        raise TypeError(f"num_envs must be an int, got {type(num_envs).__name__}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
    if task is not None and task not in TASKS:
        raise ValueError(f"task must be None or one of {TASKS}, got {task!r}")
    if seed is not None and (
        isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0
    ):
        raise ValueError(f"seed must be None or an int >= 0, got {seed!r}")


def pop_ood_marker_std(options: dict[str, Any]) -> float | None:
    """Pop and check ``options["ood_marker_std"]`` of both table-top scenes' ``reset``: the
    standard deviation of the markers' out-of-distribution ``x, y`` (``None`` when absent)."""
    sigma = options.pop("ood_marker_std", None)
    if sigma is None:
        return None
    if (
        isinstance(sigma, bool)
        or not isinstance(sigma, (int, float, np.integer, np.floating))
        or not np.isfinite(sigma)
        or sigma <= 0
    ):
        raise ValueError(f"ood_marker_std must be a positive number, got {sigma!r}")
    if "reset_mask" in options:
        raise ValueError("ood_marker_std resets every env: give no reset_mask with it")
    return float(sigma)


def _batch(state: npt.ArrayLike) -> npt.NDArray[np.float64]:
    s = np.asarray(state, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 23:
        raise ValueError(f"state must have shape [B, 23], got {s.shape}")
    return s


def _open(x: Tensor) -> Tensor:
    return (x[:, 3] - x[:, 4]) > OPEN_OPENING


def _grasped(x: Tensor) -> Tensor:
    near = torch.linalg.vector_norm(x[:, EEF] - x[:, MOV], dim=1) < GRASP_DISTANCE
    return near & ((x[:, 3] - x[:, 4]) < GRASP_OPENING)


def _on_unm(x: Tensor) -> Tensor:
    offset = x[:, MOV] - x[:, UNM]
    level = (offset[:, 2] - 2 * CUBE_HALF_SIZE).abs() < STACK_TOLERANCE
    return level & (offset[:, :2].abs().amax(dim=1) < CUBE_HALF_SIZE)


def _at_goal(x: Tensor, goal: Tensor) -> Tensor:
    """``mov`` within ``STACK_TOLERANCE`` of the goal's height and a cube's half size of it
    horizontally: Stack's goal is the resting place on top of ``unm``, which never moves, so
    this is :func:`mov_on_unm` read from the goal (and the reward reads no ``unm`` variable)."""
    offset = x[:, MOV] - goal
    level = offset[:, 2].abs() < STACK_TOLERANCE
    return level & (offset[:, :2].abs().amax(dim=1) < CUBE_HALF_SIZE)


def _numpy(predicate: Any, state: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    return predicate(torch.from_numpy(_batch(state))).numpy()


def gripper_open(state: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """``[B]`` whether the fingers are open."""
    return _numpy(_open, state)


def mov_grasped(state: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """``[B]`` whether ``mov`` sits between closed fingers."""
    return _numpy(_grasped, state)


def mov_on_unm(state: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """``[B]`` whether ``mov`` rests on top of ``unm``: centres within a cube's half size
    horizontally and ``mov`` one cube height above ``unm`` within ``STACK_TOLERANCE``."""
    return _numpy(_on_unm, state)


def sample_goal(
    task: str, state: npt.ArrayLike, rng: np.random.Generator
) -> npt.NDArray[np.float64]:
    """``[B, 3]`` goals for ``task`` given the episodes' first states ``[B, 23]``."""
    s = _batch(state)
    b = s.shape[0]
    if task == "reach":
        return rng.uniform(POINT_LOW, POINT_HIGH, size=(b, 3))
    if task == "lift":
        low = np.array([*OBJECT_LOW, LIFT_MIN_HEIGHT])
        high = np.array([*OBJECT_HIGH, EEF_HIGH[2]])
        return rng.uniform(low, high, size=(b, 3))
    if task == "stack":
        return s[:, UNM] + np.array([0.0, 0.0, 2 * CUBE_HALF_SIZE])
    if task == "push":
        xy = rng.uniform(OBJECT_LOW, OBJECT_HIGH, size=(b, 2))
        return np.concatenate([xy, np.full((b, 1), CUBE_HALF_SIZE)], axis=1)
    raise ValueError(f"task must be one of {TASKS}, got {task!r}")


def torch_reward(task: str, x: Tensor, goal: Tensor) -> Tensor:
    """``[N]`` reward of App. D.4 for ``task`` in torch: ``x [N, k]`` holds the first
    ``k = len(READS[task])`` state variables (any float dtype), ``goal [N, 3]``.

    The one definition of the rewards: :func:`reward` evaluates it in float64 on numpy states,
    the task agent's true-reward reference (:attr:`cdl.envs.TaskSpec.true_reward`) on the
    states a model predicts."""
    if task not in READS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    if task == "reach":
        return 1.0 - torch.tanh(10.0 * (x[:, EEF] - goal).abs().sum(dim=-1))
    if task == "push":
        return 1.0 - torch.tanh(10.0 * (x[:, MOV] - goal).abs().sum(dim=-1))
    l1_mov = (x[:, EEF] - x[:, MOV]).abs().sum(dim=-1)
    approach = 0.1 * (1.0 - l1_mov / 1.2) * _open(x).to(x.dtype)
    grasped = _grasped(x)
    to_goal = 1.0 - (x[:, MOV] - goal).abs().sum(dim=-1) / 1.2
    if task == "lift":
        return torch.where(grasped, 0.3 + 0.5 * to_goal, approach)
    stacked = ~grasped & _at_goal(x, goal)
    two = torch.full_like(to_goal, 2.0)
    return torch.where(grasped, 0.35 + to_goal, torch.where(stacked, two, approach))


def reward(task: str, state: npt.ArrayLike, goal: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """``[B]`` reward of App. D.4 for ``task`` in states ``[B, 23]`` with goals ``[B, 3]``."""
    s = _batch(state)
    g = np.asarray(goal, dtype=np.float64)
    if g.shape != (s.shape[0], 3):
        raise ValueError(f"goal must have shape [{s.shape[0]}, 3], got {g.shape}")
    if task not in READS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    x = torch.from_numpy(np.ascontiguousarray(s[:, : len(READS[task])]))
    return torch_reward(task, x, torch.from_numpy(g)).numpy()


class ScriptedTaskPolicy:
    """A scripted reference for a task, built from the collection skills
    (:mod:`cdl.envs.manipulation.skills`): what a hand-written controller that knows the task
    reaches, beside which a learned agent's episode reward can be read.

    * Reach: ``Reach(goal)`` with the gripper open, then hold still;
    * Lift: ``Grasp(mov)``, then ``Lift(goal)``, then hold with the gripper closed;
    * Stack: ``Grasp(mov)``, ``Lift`` to ``HOVER`` above the goal, ``Lift(goal)`` (down onto
      ``unm``), ``Open``, then hold still;
    * Push: ``Grasp(mov)``, ``Lift`` to ``HOVER`` above the goal, ``Lift(goal)``, ``Open``.

    One script per env of a batch; :meth:`reset` starts new episodes (the evaluation builds a
    fresh policy per batch of episodes). Each script is planned on the goal of its episode's
    first step.
    """

    def __init__(self, task: str, num_envs: int) -> None:
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {task!r}")
        if (
            isinstance(num_envs, bool)
            or not isinstance(num_envs, (int, np.integer))
            or num_envs < 1
        ):
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        self.task = task
        self.num_envs = int(num_envs)
        self._plans: list[list[Skill]] | None = None
        self._hold = np.full(self.num_envs, OPEN)

    def reset(self) -> None:
        """Forget the scripts: the next :meth:`act` plans new episodes."""
        self._plans = None

    def _plan(self, goal: npt.NDArray[np.float64]) -> list[Skill]:
        goal = np.clip(goal, POINT_LOW, POINT_HIGH)
        if self.task == "reach":
            return [Reach(target=goal, gripper=OPEN)]
        if self.task == "lift":
            return [Grasp(obj=0), Lift(goal)]
        above = np.append(goal[:2], min(goal[2] + HOVER, POINT_HIGH[2]))
        return [Grasp(obj=0), Lift(above), Lift(goal), Open()]

    def act(self, state: npt.ArrayLike, goal: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """``[B, 4]`` actions for states ``[B, 23]`` and goals ``[B, 3]``."""
        s = _batch(state)
        g = np.asarray(goal, dtype=np.float64)
        if s.shape[0] != self.num_envs or g.shape != (self.num_envs, 3):
            raise ValueError(
                f"state and goal must have shapes [{self.num_envs}, 23] and "
                f"[{self.num_envs}, 3], got {s.shape} and {g.shape}"
            )
        if self._plans is None:
            self._plans = [self._plan(g[i]) for i in range(self.num_envs)]
            self._hold[:] = OPEN
        out = np.zeros((self.num_envs, 4), dtype=np.float32)
        for i, plan in enumerate(self._plans):
            action = None
            while plan and (action := plan[0].act(s[i])) is None:
                done = plan.pop(0)
                self._hold[i] = OPEN if isinstance(done, (Open, Reach)) else CLOSED
            out[i] = action if action is not None else (0.0, 0.0, 0.0, self._hold[i])
        return out
