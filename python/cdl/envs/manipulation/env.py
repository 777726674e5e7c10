"""``ManipulationEnv``: the paper's robosuite table-top scene as a batched gymnasium env.

State (23 continuous variables, table frame, metres / finger-joint radians)::

    eef_x eef_y eef_z  gripper_l gripper_r  mov_{x,y,z}  unm_{x,y,z}  rand_{x,y,z}
    mkr1_{x,y,z}  mkr2_{x,y,z}  mkr3_{x,y,z}

Action (4-D continuous in ``[-1, 1]``): end-effector displacement ``(dx, dy, dz)`` in units of
``MAX_DISPLACEMENT`` = 5 cm, and the gripper command (``-1`` open, ``+1`` closed; the paper's
"degree to which the gripper is opened" on a ``[-1, 1]`` scale).

The env follows the conventions of :mod:`cdl.envs._vector` (float32 ``[B, d]`` observations,
NEXT_STEP autoreset, ``set_state``, ``ground_truth_graph``, exact ``copy.deepcopy`` and
``pickle``); ``B = num_envs`` robosuite scenes
are stepped one after another in this process (use worker processes for parallelism, see
:mod:`cdl.envs.manipulation.collect`). Episodes are truncated after ``horizon`` steps (250).

Ground truth (:func:`ground_truth_graph`). The object-level truth of App. C.1.2 is: the action
moves ``eef``, ``gripper`` and ``mov`` (controllable); ``unm`` and ``rand`` block ``eef``,
``gripper`` and ``mov`` (action-relevant); the markers are action-irrelevant. Expansion to the
23 variables:

1. within the interacting group {eef, gripper, mov} every variable depends on every variable
   of the group and on the action (the OSC controller couples the axes, a held or pushed
   ``mov`` moves with the end-effector and blocks it and the fingers, all within one 0.1 s step);
2. every variable of ``unm`` and ``rand`` is a cause of every variable of the group (a
   blocker's full position decides a contact). Their ``z`` never changes (the cubes sit on the
   table), so no learner can detect the edges from ``unm_z`` and ``rand_z``; they are kept so
   that the variable-level partition equals the object-level one;
3. ``unm`` (fixed), ``rand`` and each marker (independent random walks per axis, clipped)
   depend only on themselves: the diagonal (Assumption A3).

Rewards: with ``task="reach" | "lift" | "stack"`` the env returns the App. D.4 reward against a
goal sampled at every reset (``env.goal``, ``[B, 3]``, see :mod:`cdl.envs.manipulation.tasks`);
without a task the reward is 0.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import numpy.typing as npt

from cdl.envs._vector import RustVectorEnv, SingleEnv
from cdl.envs.manipulation import tasks
from cdl.envs.manipulation.layout import (
    ACTION_RELEVANT_OBJECTS,
    CONTROLLABLE_OBJECTS,
    OBJECT_NAMES,
    object_slices,
    variables,
)
from cdl.envs.manipulation.scene import TableTopScene

__all__ = [
    "OBJECT_NAMES",
    "ManipulationEnv",
    "ground_truth_graph",
    "make_single",
    "object_slices",
    "variables",
]


def ground_truth_graph() -> npt.NDArray[np.bool_]:
    """The ``(23, 24)`` ground-truth graph (row = effect, column = cause, last column = action),
    expanded from the object-level truth as documented in the module docstring."""
    slices = object_slices()
    d = sum(s.stop - s.start for s in slices.values())
    graph = np.zeros((d, d + 1), dtype=np.bool_)
    for effect in CONTROLLABLE_OBJECTS:
        rows = slices[effect]
        for cause in (*CONTROLLABLE_OBJECTS, *ACTION_RELEVANT_OBJECTS):
            graph[rows, slices[cause]] = True
        graph[rows, d] = True
    graph[np.arange(d), np.arange(d)] = True
    return graph


class _SceneCore:
    """The :class:`cdl.envs._vector.BatchedCore` over ``B`` robosuite scenes (Python, serial).

    Env ``i`` draws one episode seed per reset from its own stream ``default_rng(seed_i)``, so a
    seeded run gives the same episodes whatever the batch layout or the process.
    """

    def __init__(
        self, num_envs: int, horizon: int, robot: str, task: str | None, seed: int | None
    ) -> None:
        self.scenes = [TableTopScene(robot=robot, horizon=horizon) for _ in range(num_envs)]
        self.robot = robot
        self.horizon = horizon
        self.task = task
        base = int(np.random.default_rng().integers(2**62)) if seed is None else int(seed)
        self.streams = [np.random.default_rng(base + i) for i in range(num_envs)]
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.pending_reset = np.zeros(num_envs, dtype=np.bool_)
        self.goal = np.zeros((num_envs, 3))
        self._state = np.zeros(23)

    @property
    def num_envs(self) -> int:
        return len(self.scenes)

    def _reset_one(self, i: int, obs: npt.NDArray[np.float32]) -> None:
        scene = self.scenes[i]
        stream = self.streams[i]
        scene.seed_scene(int(stream.integers(2**63)))
        scene.reset()
        obs[i] = scene.state(self._state)
        if self.task is not None:
            self.goal[i] = tasks.sample_goal(self.task, obs[i : i + 1], stream)[0]
        self.t[i] = 0
        self.pending_reset[i] = False

    def reset(
        self,
        obs: npt.NDArray[np.float32],
        seeds: npt.NDArray[np.uint64] | None,
        mask: npt.NDArray[np.bool_] | None,
    ) -> None:
        for i in range(self.num_envs):
            if mask is not None and not mask[i]:
                obs[i] = self.scenes[i].state(self._state)
                continue
            if seeds is not None:
                self.streams[i] = np.random.default_rng(int(seeds[i]))
            self._reset_one(i, obs)

    def step(
        self,
        actions: npt.NDArray[Any],
        obs: npt.NDArray[np.float32],
        reward: npt.NDArray[np.float64],
        terminated: npt.NDArray[np.bool_],
        truncated: npt.NDArray[np.bool_],
    ) -> None:
        finite = np.isfinite(actions).all(axis=1)
        if not finite.all():
            i = int(np.argmin(finite))
            raise ValueError(f"actions of env {i} are not finite: {actions[i]}")
        terminated[:] = False
        reward[:] = 0.0
        stepped = ~self.pending_reset
        for i, scene in enumerate(self.scenes):
            if not stepped[i]:
                self._reset_one(i, obs)
                truncated[i] = False
                continue
            scene.step_atomic(actions[i].astype(np.float64))
            obs[i] = scene.state(self._state)
            self.t[i] += 1
            truncated[i] = self.t[i] >= self.horizon
            self.pending_reset[i] = truncated[i]
        if self.task is not None and stepped.any():
            reward[stepped] = tasks.reward(self.task, obs[stepped], self.goal[stepped])

    def set_state(self, obs: npt.NDArray[np.float32]) -> None:
        for i, scene in enumerate(self.scenes):
            scene.set_state(obs[i].astype(np.float64))
            if self.task is not None:
                self.goal[i] = tasks.sample_goal(self.task, obs[i : i + 1], self.streams[i])[0]
        self.t[:] = 0
        self.pending_reset[:] = False

    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        return ground_truth_graph()


class ManipulationEnv(RustVectorEnv):
    """The paper's manipulation environment: ``num_envs`` robosuite table-top scenes.

    Args:
        num_envs: number of scenes ``B`` (stepped serially in this process).
        horizon: episode length (the paper: 250 steps at 10 Hz).
        robot: robosuite robot (the paper: UR5e).
        task: ``None`` (reward 0) or one of ``"reach"``, ``"lift"``, ``"stack"`` (App. D.4).
        seed: env ``i``'s episode stream starts from ``seed + i`` (random if None).
        copy: see :class:`cdl.envs._vector.RustVectorEnv`.
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        horizon: int = 250,
        robot: str = "UR5e",
        task: str | None = None,
        seed: int | None = None,
        copy: bool = True,
    ) -> None:
        tasks.check_env_arguments(num_envs, horizon, task, seed)
        self._scene_core = _SceneCore(int(num_envs), int(horizon), robot, task, seed)
        self.horizon = int(horizon)
        self.task = task
        super().__init__(self._scene_core, variables(), copy=copy)

    @property
    def goal(self) -> npt.NDArray[np.float64]:
        """``[B, 3]`` goals of the current episodes (zeros without a task)."""
        return self._scene_core.goal.copy()

    @property
    def episode_length(self) -> int:
        """Steps per episode (``horizon``)."""
        return self.horizon

    def reset(
        self, *, seed: int | Any = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """See :meth:`cdl.envs._vector.RustVectorEnv.reset`.

        ``options["ood_marker_std"] = sigma`` starts out-of-distribution episodes, for every env
        (no ``reset_mask`` with it): after the reset, env ``i`` draws its markers' ``x, y`` from
        ``N(0, sigma^2)`` with its episode stream (the OOD states of the prediction protocol and
        of the tasks). A marker outside its range walks unclipped, so it stays outside."""
        options = dict(options or {})
        sigma = tasks.pop_ood_marker_std(options)
        obs, info = super().reset(seed=seed, options=options)
        if sigma is None:
            return obs, info
        core = self._scene_core
        for i, scene in enumerate(core.scenes):
            scene.place_markers(core.streams[i].normal(0.0, sigma, size=(3, 2)))
            self._obs[i] = scene.state(core._state)
        return (self._obs.copy() if self.copy else self._obs), info

    @property
    def scenes(self) -> list[TableTopScene]:
        """The robosuite scenes (for rendering or inspection; do not step them directly)."""
        return self._scene_core.scenes

    def __getstate__(self) -> dict[str, Any]:
        """The state to pickle or copy: the constructor's arguments and the exact dynamic state
        (each scene's :meth:`~cdl.envs.manipulation.TableTopScene.snapshot`: MuJoCo data,
        robosuite's controller state, the scene's random stream and clock; each env's episode
        stream, step counter, pending autoreset and goal; the returned buffers and gymnasium's
        generator), so that a copy (``copy.deepcopy``, ``pickle``) steps exactly as the original
        does from here on."""
        core = self._scene_core
        return {
            "settings": {
                "num_envs": self.num_envs,
                "horizon": self.horizon,
                "robot": core.robot,
                "task": self.task,
                "copy": self.copy,
            },
            "scenes": [scene.snapshot() for scene in core.scenes],
            "streams": [copy.deepcopy(s.bit_generator.state) for s in core.streams],
            "t": core.t.copy(),
            "pending_reset": core.pending_reset.copy(),
            "goal": core.goal.copy(),
            "buffers": [b.copy() for b in self._buffers()],
            "reset_once": self._reset_once,
            "np_random": copy.deepcopy(self._np_random),
            "np_random_seed": getattr(self, "_np_random_seed", None),
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        env = ManipulationEnv(**state["settings"], seed=0)
        self.__dict__.update(env.__dict__)
        core = self._scene_core
        for scene, snapshot in zip(core.scenes, state["scenes"], strict=True):
            scene.restore(snapshot)
        for stream, bits in zip(core.streams, state["streams"], strict=True):
            stream.bit_generator.state = copy.deepcopy(bits)
        core.t[:] = state["t"]
        core.pending_reset[:] = state["pending_reset"]
        core.goal[:] = state["goal"]
        for buffer, value in zip(self._buffers(), state["buffers"], strict=True):
            buffer[...] = value
        self._reset_once = state["reset_once"]
        self._np_random = copy.deepcopy(state["np_random"])
        self._np_random_seed = state["np_random_seed"]

    def _buffers(self) -> tuple[npt.NDArray[Any], ...]:
        return self._obs, self._reward, self._terminated, self._truncated

    def close_extras(self, **kwargs: Any) -> None:
        for scene in self._scene_core.scenes:
            scene.close()


def make_single(**kwargs: Any) -> SingleEnv:
    """A single-env ``gymnasium.Env`` (``gymnasium.make("cdl/Manipulation-v0", ...)``)."""
    kwargs.pop("num_envs", None)
    render_mode = kwargs.pop("render_mode", None)
    return SingleEnv(ManipulationEnv(1, **kwargs), render_mode=render_mode)
