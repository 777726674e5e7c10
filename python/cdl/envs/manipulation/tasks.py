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
  resting position on top of ``unm``.

Predicates (functions of the state only): ``mov`` is *grasped* when the end-effector is within
``GRASP_DISTANCE`` of its centre and the fingers are closed past ``GRASP_OPENING``; the gripper
is *open* when the finger opening (left minus right finger joint) exceeds ``OPEN_OPENING``.

Goals: Reach uniform in the end-effector box (no lower than a cube's centre); Lift ``x, y``
uniform in the object range and ``z`` uniform in ``[LIFT_MIN_HEIGHT, 0.2]``; Push ``x, y``
uniform in the object range on the table; Stack on top of ``unm``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cdl.envs.manipulation.layout import CUBE_HALF_SIZE, EEF_HIGH, OBJECT_HIGH, OBJECT_LOW
from cdl.envs.manipulation.skills import POINT_HIGH, POINT_LOW

__all__ = [
    "TASKS",
    "check_env_arguments",
    "gripper_open",
    "mov_grasped",
    "mov_on_unm",
    "reward",
    "sample_goal",
]

TASKS = ("reach", "lift", "stack", "push")
GRASP_DISTANCE = 0.02
GRASP_OPENING = 0.01
OPEN_OPENING = 0.015
LIFT_MIN_HEIGHT = 0.1
STACK_TOLERANCE = 0.01

EEF, MOV, UNM = slice(0, 3), slice(5, 8), slice(8, 11)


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


def _batch(state: npt.ArrayLike) -> npt.NDArray[np.float64]:
    s = np.asarray(state, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 23:
        raise ValueError(f"state must have shape [B, 23], got {s.shape}")
    return s


def _l1(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    return np.abs(a - b).sum(axis=-1)


def gripper_open(state: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """``[B]`` whether the fingers are open."""
    s = _batch(state)
    return (s[:, 3] - s[:, 4]) > OPEN_OPENING


def mov_grasped(state: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """``[B]`` whether ``mov`` sits between closed fingers."""
    s = _batch(state)
    near = np.linalg.norm(s[:, EEF] - s[:, MOV], axis=1) < GRASP_DISTANCE
    return near & ((s[:, 3] - s[:, 4]) < GRASP_OPENING)


def mov_on_unm(state: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """``[B]`` whether ``mov`` rests on top of ``unm``: centres within a cube's half size
    horizontally and ``mov`` one cube height above ``unm`` within ``STACK_TOLERANCE``."""
    s = _batch(state)
    offset = s[:, MOV] - s[:, UNM]
    level = np.abs(offset[:, 2] - 2 * CUBE_HALF_SIZE) < STACK_TOLERANCE
    return level & (np.abs(offset[:, :2]).max(axis=1) < CUBE_HALF_SIZE)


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


def reward(task: str, state: npt.ArrayLike, goal: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """``[B]`` reward of App. D.4 for ``task`` in states ``[B, 23]`` with goals ``[B, 3]``."""
    s = _batch(state)
    g = np.asarray(goal, dtype=np.float64)
    if g.shape != (s.shape[0], 3):
        raise ValueError(f"goal must have shape [{s.shape[0]}, 3], got {g.shape}")
    if task == "reach":
        return 1.0 - np.tanh(10.0 * _l1(s[:, EEF], g))
    if task == "push":
        return 1.0 - np.tanh(10.0 * _l1(s[:, MOV], g))
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    approach = 0.1 * (1.0 - _l1(s[:, EEF], s[:, MOV]) / 1.2) * gripper_open(s)
    grasped = mov_grasped(s)
    to_goal = 1.0 - _l1(s[:, MOV], g) / 1.2
    if task == "lift":
        return np.where(grasped, 0.3 + 0.5 * to_goal, approach)
    stacked = ~grasped & mov_on_unm(s)
    return np.where(grasped, 0.35 + to_goal, np.where(stacked, 2.0, approach))
