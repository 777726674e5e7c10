"""Scripted skills and the Uniform transition-collection policy (App. C.2.3 of the paper).

The paper explores the manipulation scene with six parameterised skills (following MAPLE,
Nasiriany et al. 2021); dynamics are still learned on the *atomic* actions the skills emit:

* ``reach``: move the end-effector to an object's position or to a point (<= 50 steps);
* ``grasp``: open, hover above the object (or point), descend and close (<= 50 steps);
* ``lift``: keep the gripper closed and carry whatever it holds to a point (<= 50 steps);
* ``push``: with the object at ``p``, go to ``p + delta`` (from above) and sweep to
  ``p + Delta`` with closed fingers (<= 50 steps);
* ``open``: open the gripper (4 steps);
* ``atomic``: one atomic action.

Every skill is a small closed-loop script over the 23-variable state (table frame, see
:mod:`cdl.envs.manipulation.env`): :meth:`Skill.act` returns the next 4-D atomic action
``(dx, dy, dz, gripper)`` in ``[-1, 1]`` (gripper ``-1`` open, ``+1`` closed), or ``None`` when the
skill is done. The displacement is a proportional command ``(target - eef) / MAX_DISPLACEMENT``
clipped to ``[-1, 1]``.

:class:`UniformPolicy` is the paper's *Uniform* baseline collection policy: whenever a skill
ends it draws the next one uniformly over the six skills, its target uniformly over the three
cubes and a free point, and its parameters uniformly over their ranges.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from cdl.envs.manipulation.layout import CUBE_HALF_SIZE, EEF_HIGH, EEF_LOW, MAX_DISPLACEMENT

__all__ = [
    "OBJECTS",
    "SKILLS",
    "Atomic",
    "Grasp",
    "Lift",
    "Open",
    "Push",
    "Reach",
    "Skill",
    "UniformPolicy",
    "object_position",
]

OBJECTS = ("mov", "unm", "rand")
"""Objects a skill can target, in state order (their positions are state[5:8], [8:11], [11:14])."""
SKILLS = ("reach", "grasp", "lift", "push", "open", "atomic")
HOVER = 0.08
"""Height above a grasp or push start point from which the gripper descends."""
TOLERANCE = 0.01
OPEN, CLOSED = -1.0, 1.0
POINT_LOW = np.array([EEF_LOW[0], EEF_LOW[1], CUBE_HALF_SIZE])
POINT_HIGH = EEF_HIGH
"""Free target points: the end-effector box, no lower than a cube's centre (lower targets only
press the fingers into the table)."""
PUSH_OFFSET = np.array([0.1, 0.1, 0.04])
"""``delta`` and ``Delta`` of ``push`` are uniform in ``[-PUSH_OFFSET[:2], PUSH_OFFSET[:2]] x
[0, PUSH_OFFSET[2]]`` around the object."""


def object_position(state: npt.NDArray[np.floating], obj: int) -> npt.NDArray[np.float64]:
    """Position (table frame) of object ``obj`` (an index into :data:`OBJECTS`)."""
    if not 0 <= obj < len(OBJECTS):
        raise ValueError(f"obj must be an index into {OBJECTS}, got {obj}")
    return np.asarray(state[5 + 3 * obj : 8 + 3 * obj], dtype=np.float64)


def _move(state: npt.NDArray[np.floating], target: npt.ArrayLike, gripper: float) -> np.ndarray:
    displacement = (np.asarray(target) - state[0:3]) / MAX_DISPLACEMENT
    return np.append(np.clip(displacement, -1.0, 1.0), gripper)


def _point(target: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    point = np.asarray(target, dtype=np.float64)
    if point.shape != (3,) or not np.isfinite(point).all():
        raise ValueError(f"{name} must be 3 finite numbers, got {target!r}")
    return point


class Skill(abc.ABC):
    """A closed-loop script of at most ``max_steps`` atomic actions."""

    name: ClassVar[str]
    max_steps: ClassVar[int] = 50

    def __init__(self) -> None:
        self.steps = 0

    def act(self, state: npt.NDArray[np.floating]) -> npt.NDArray[np.float32] | None:
        """The next atomic action for ``state``, or ``None`` once the skill is done."""
        if self.steps >= self.max_steps:
            return None
        action = self._act(np.asarray(state, dtype=np.float64))
        if action is None:
            return None
        self.steps += 1
        return action.astype(np.float32)

    @abc.abstractmethod
    def _act(self, state: npt.NDArray[np.float64]) -> np.ndarray | None: ...


class _TargetSkill(Skill):
    """A skill aimed at a fixed point ``target`` or at the live position of object ``obj``."""

    def __init__(self, target: npt.ArrayLike | None, obj: int | None) -> None:
        super().__init__()
        if (target is None) == (obj is None):
            raise ValueError(f"{self.name} needs exactly one of target= and obj=")
        if obj is not None:
            object_position(np.zeros(23), obj)
        self.target = None if target is None else _point(target, "target")
        self.obj = obj

    def _target(self, state: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        if self.obj is not None:
            return object_position(state, self.obj)
        assert self.target is not None
        return self.target


def _hover(state: npt.NDArray[np.float64], point: np.ndarray, gripper: float) -> np.ndarray | None:
    """The move towards ``HOVER`` above ``point``, or None once there."""
    above = np.append(point[:2], min(point[2] + HOVER, EEF_HIGH[2]))
    if np.linalg.norm(above - state[0:3]) < 2 * TOLERANCE:
        return None
    return _move(state, above, gripper)


class Reach(_TargetSkill):
    """Move the end-effector to ``target`` (a point, or the live position of object ``obj``)
    holding the gripper command ``gripper``; done within ``TOLERANCE``."""

    name = "reach"

    def __init__(
        self, target: npt.ArrayLike | None = None, obj: int | None = None, gripper: float = OPEN
    ) -> None:
        super().__init__(target, obj)
        self.gripper = float(gripper)

    def _act(self, state: npt.NDArray[np.float64]) -> np.ndarray | None:
        target = self._target(state)
        if np.linalg.norm(target - state[0:3]) < TOLERANCE:
            return None
        return _move(state, target, self.gripper)


class Grasp(_TargetSkill):
    """Open, hover ``HOVER`` above the target (object ``obj``'s live position or a point),
    descend onto it (until within ``TOLERANCE`` or stalled) and close the fingers for
    ``close_steps`` steps."""

    name = "grasp"

    def __init__(
        self, target: npt.ArrayLike | None = None, obj: int | None = None, close_steps: int = 6
    ) -> None:
        super().__init__(target, obj)
        self.close_steps = int(close_steps)
        self.phase = "hover"
        self.closed = 0
        self.last_z = np.inf

    def _act(self, state: npt.NDArray[np.float64]) -> np.ndarray | None:
        target = self._target(state)
        eef = state[0:3]
        if self.phase == "hover":
            if (action := _hover(state, target, OPEN)) is not None:
                return action
            self.phase = "descend"
        if self.phase == "descend":
            stalled = self.last_z - eef[2] < 1e-3
            self.last_z = eef[2]
            if np.linalg.norm(target - eef) >= TOLERANCE and not stalled:
                return _move(state, target, OPEN)
            self.phase = "close"
        if self.closed >= self.close_steps:
            return None
        self.closed += 1
        return np.array([0.0, 0.0, 0.0, CLOSED])


class Lift(Skill):
    """Keep the gripper closed and move the end-effector (with what it holds) to ``target``."""

    name = "lift"

    def __init__(self, target: npt.ArrayLike) -> None:
        super().__init__()
        self.target = _point(target, "target")

    def _act(self, state: npt.NDArray[np.float64]) -> np.ndarray | None:
        if np.linalg.norm(self.target - state[0:3]) < TOLERANCE:
            return None
        return _move(state, self.target, CLOSED)


class Push(Skill):
    """With object ``obj`` at ``p`` when the skill starts: hover above ``p + delta``, descend to
    it and sweep to ``p + Delta`` with closed fingers."""

    name = "push"

    def __init__(self, obj: int, delta: npt.ArrayLike, Delta: npt.ArrayLike) -> None:
        super().__init__()
        object_position(np.zeros(23), obj)
        self.obj = obj
        self.delta = _point(delta, "delta")
        self.Delta = _point(Delta, "Delta")
        self.start: npt.NDArray[np.float64] | None = None
        self.end: npt.NDArray[np.float64] | None = None
        self.phase = "hover"

    def _act(self, state: npt.NDArray[np.float64]) -> np.ndarray | None:
        if self.start is None or self.end is None:
            p = object_position(state, self.obj)
            self.start = np.clip(p + self.delta, POINT_LOW, POINT_HIGH)
            self.end = np.clip(p + self.Delta, POINT_LOW, POINT_HIGH)
        eef = state[0:3]
        if self.phase == "hover":
            if (action := _hover(state, self.start, CLOSED)) is not None:
                return action
            self.phase = "descend"
        if self.phase == "descend":
            if np.linalg.norm(self.start - eef) >= TOLERANCE:
                return _move(state, self.start, CLOSED)
            self.phase = "sweep"
        if np.linalg.norm(self.end - eef) < TOLERANCE:
            return None
        return _move(state, self.end, CLOSED)


class Open(Skill):
    """Open the gripper, holding the end-effector still (4 steps)."""

    name = "open"
    max_steps = 4

    def _act(self, state: npt.NDArray[np.float64]) -> np.ndarray | None:
        return np.array([0.0, 0.0, 0.0, OPEN])


class Atomic(Skill):
    """Apply one given atomic action."""

    name = "atomic"
    max_steps = 1

    def __init__(self, action: npt.ArrayLike) -> None:
        super().__init__()
        self.action = np.asarray(action, dtype=np.float64)
        if self.action.shape != (4,) or not np.isfinite(self.action).all():
            raise ValueError(f"action must be 4 finite numbers, got {action!r}")

    def _act(self, state: npt.NDArray[np.float64]) -> np.ndarray | None:
        return np.clip(self.action, -1.0, 1.0)


class UniformPolicy:
    """The *Uniform* collection policy: a new skill, uniform over :data:`SKILLS`, whenever the
    current one ends; its target uniform over the three cubes and a free point (reach, grasp),
    its object uniform over the cubes (push), and its parameters uniform over their ranges:
    points in ``POINT_LOW .. POINT_HIGH``, push offsets in ``PUSH_OFFSET`` boxes, atomic actions
    in ``[-1, 1]^4``.

    Args:
        rng: the policy's random stream (seed it for reproducible collection).
    """

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.skill: Skill | None = None
        self.gripper = OPEN

    def reset(self) -> None:
        """Forget the running skill (call at the start of every episode)."""
        self.skill = None
        self.gripper = OPEN

    def sample_skill(self) -> Skill:
        """Draw a skill with its target and parameters."""
        rng = self.rng
        name = SKILLS[int(rng.integers(len(SKILLS)))]
        target = int(rng.integers(len(OBJECTS) + 1))
        obj = target if target < len(OBJECTS) else None
        point = rng.uniform(POINT_LOW, POINT_HIGH)
        if name == "reach":
            return Reach(target=None if obj is not None else point, obj=obj, gripper=self.gripper)
        if name == "grasp":
            return Grasp(target=None if obj is not None else point, obj=obj)
        if name == "lift":
            return Lift(point)
        if name == "push":
            low = np.array([-PUSH_OFFSET[0], -PUSH_OFFSET[1], 0.0])
            delta, Delta = rng.uniform(low, PUSH_OFFSET, size=(2, 3))
            return Push(int(rng.integers(len(OBJECTS))), delta, Delta)
        if name == "open":
            return Open()
        return Atomic(rng.uniform(-1.0, 1.0, 4))

    def act(self, state: npt.NDArray[np.floating]) -> npt.NDArray[np.float32]:
        """The next atomic action; starts a new skill when the current one is done."""
        while True:
            if self.skill is None:
                self.skill = self.sample_skill()
            action = self.skill.act(state)
            if action is not None:
                self.gripper = float(action[3])
                return action
            self.skill = None
