"""``TableTopEnv``: the manipulation scene's causal structure on rapier3d, batched in Rust.

The 23 variables, the 4-D action, the reset ranges, the skills and the tasks are those of
:class:`cdl.envs.manipulation.ManipulationEnv` (see :mod:`cdl.envs.manipulation.layout`), so
that a model, a skill policy or a task written for one runs on the other. The mechanism (a
floating gripper with two fingers, a grasp rule, quasi-static contact steps solved by rapier,
and where it differs from robosuite) is documented in the ``cdl-tabletop`` crate and in
``docs/tabletop.md``.

* ``ground_truth_graph()`` is the structural graph, identical to the robosuite scene's;
  :func:`check_ground_truth` verifies it by interventions (in Rust, in parallel).
* ``policy_actions("skills")`` is the Uniform skill policy of the paper's collection (App.
  C.2.3): one :class:`cdl.envs.manipulation.skills.UniformPolicy` per env, each with its own
  random stream, restarted at every episode.
* With ``task="reach" | "lift" | "stack" | "push"`` the env returns that task's reward against
  a goal sampled at every reset (``env.goal``); without a task the reward is 0.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from cdl import _core
from cdl.envs._vector import RustVectorEnv, SingleEnv
from cdl.envs.manipulation import tasks
from cdl.envs.manipulation.layout import variables
from cdl.envs.manipulation.skills import UniformPolicy

__all__ = [
    "GraphCheck",
    "TableTopEnv",
    "check_ground_truth",
    "ground_truth_graph",
    "make_single",
    "variables",
]


def ground_truth_graph() -> npt.NDArray[np.bool_]:
    """The ``(23, 24)`` structural graph (row = effect, column = cause, last column = action):
    the robosuite scene's graph (:func:`cdl.envs.manipulation.ground_truth_graph`)."""
    return np.asarray(_core.tabletop_structural_graph())


@dataclasses.dataclass(frozen=True, eq=False)
class GraphCheck:
    """Result of :func:`check_ground_truth`."""

    samples: int
    """Base states; each was stepped unperturbed and once per column."""
    seen: npt.NDArray[np.uint32]
    """``(23, 24)``: in how many base states perturbing column ``i`` changed ``s_j(t+1)``."""
    structural: npt.NDArray[np.bool_]
    """The structural graph the counts are checked against."""

    @property
    def confirmed(self) -> npt.NDArray[np.bool_]:
        """Structural edges seen at least once."""
        return self.structural & (self.seen > 0)

    @property
    def unseen(self) -> list[tuple[str, str]]:
        """Structural edges never seen, as ``(cause, effect)`` names."""
        return self._names(self.structural & (self.seen == 0))

    @property
    def outside(self) -> list[tuple[str, str]]:
        """Edges seen that the structural graph lacks (empty for a correct mechanism)."""
        return self._names(~self.structural & (self.seen > 0))

    @property
    def upper_bound(self) -> float:
        """95% upper confidence bound (rule of three, ``3 / samples``) on the probability that
        a perturbation shows an edge that was never seen."""
        return 3.0 / self.samples

    def _names(self, mask: npt.NDArray[np.bool_]) -> list[tuple[str, str]]:
        names = [*variables().names, "action"]
        return [(names[int(i)], names[int(j)]) for j, i in np.argwhere(mask)]


def check_ground_truth(
    samples: int = 20_000, seed: int = 0, tolerance: float = 1e-5, num_threads: int | None = None
) -> GraphCheck:
    """Interventional check of :func:`ground_truth_graph` (see the ``cdl-tabletop`` crate's
    ``truth`` module): from ``samples`` base states (half from the reset distribution, half
    with the gripper next to a cube), perturb each variable (and the action) in turn, step the
    base and the perturbed state with the same action and random-walk draws, and count the
    next-state variables that change by more than ``tolerance`` metres."""
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise ValueError(f"samples must be an int >= 1, got {samples!r}")
    if not (isinstance(tolerance, (int, float)) and np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive number, got {tolerance!r}")
    seen, structural = _core.tabletop_check_graph(int(samples), int(seed), tolerance, num_threads)
    return GraphCheck(int(samples), np.asarray(seen), np.asarray(structural))


class _Core:
    """The Rust core with the task rewards and goals (computed in numpy) on top."""

    def __init__(self, core: Any, task: str | None, seed: int) -> None:
        self.rust = core
        self.task = task
        b = core.num_envs
        self.goal = np.zeros((b, 3))
        self._goal_rng = np.random.default_rng([seed, 1])
        self._stepped = np.zeros(b, dtype=np.bool_)

    @property
    def num_envs(self) -> int:
        return int(self.rust.num_envs)

    def _new_goals(self, obs: npt.NDArray[np.float32], mask: npt.NDArray[np.bool_]) -> None:
        if self.task is not None and mask.any():
            self.goal[mask] = tasks.sample_goal(self.task, obs[mask], self._goal_rng)

    def reset(
        self,
        obs: npt.NDArray[np.float32],
        seeds: npt.NDArray[np.uint64] | None,
        mask: npt.NDArray[np.bool_] | None,
    ) -> None:
        if seeds is not None:
            self._goal_rng = np.random.default_rng([int(seeds[0]), 1])
        self.rust.reset(obs, seeds, mask)
        self._new_goals(obs, np.ones(self.num_envs, np.bool_) if mask is None else mask)

    def step(
        self,
        actions: npt.NDArray[np.float32],
        obs: npt.NDArray[np.float32],
        reward: npt.NDArray[np.float64],
        terminated: npt.NDArray[np.bool_],
        truncated: npt.NDArray[np.bool_],
    ) -> None:
        if self.task is None:
            self.rust.step(actions, obs, reward, terminated, truncated)
            return
        resetting = self.rust.elapsed_steps() >= self.rust.episode_length
        self.rust.step(actions, obs, reward, terminated, truncated)
        self._new_goals(obs, resetting)
        stepped = ~resetting
        reward[stepped] = tasks.reward(self.task, obs[stepped], self.goal[stepped])

    def set_state(self, obs: npt.NDArray[np.float32]) -> None:
        self.rust.set_state(obs)
        self._new_goals(obs, np.ones(self.num_envs, np.bool_))

    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        return np.asarray(self.rust.ground_truth_graph())


class TableTopEnv(RustVectorEnv):
    """``num_envs`` rapier table-top scenes stepped in parallel in Rust.

    Args:
        num_envs: number of scenes ``B``.
        horizon: episode length in steps (the robosuite scene's: 250).
        min_separation: smallest distance between the cubes' reset centres (metres).
        task: ``None`` (reward 0) or one of ``"reach"``, ``"lift"``, ``"stack"``, ``"push"``.
        seed: env ``i``'s stream starts from ``seed + i`` (random if None).
        num_threads: threads of the step (None: all cores); results do not depend on it.
        copy: see :class:`cdl.envs._vector.RustVectorEnv`.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (gymnasium declares an instance attribute)
        **RustVectorEnv.metadata,
        "render_modes": ["rgb_array"],
    }

    def __init__(
        self,
        num_envs: int = 1,
        *,
        horizon: int = 250,
        min_separation: float = 0.1,
        task: str | None = None,
        seed: int | None = None,
        num_threads: int | None = None,
        copy: bool = True,
        render_mode: str | None = None,
    ) -> None:
        tasks.check_env_arguments(num_envs, horizon, task, seed)
        if num_threads is not None and (not isinstance(num_threads, int) or num_threads < 1):
            raise ValueError(f"num_threads must be None or an int >= 1, got {num_threads!r}")
        base = int(np.random.default_rng().integers(2**62)) if seed is None else int(seed)
        rust = _core.TableTopCore(
            int(num_envs), int(horizon), float(min_separation), base, num_threads
        )
        self.horizon = int(horizon)
        self.min_separation = float(min_separation)
        self.task = task
        self._table = _Core(rust, task, base)
        self._policies = [UniformPolicy(np.random.default_rng([base, i])) for i in range(num_envs)]
        super().__init__(self._table, variables(), copy=copy, render_mode=render_mode)

    @property
    def goal(self) -> npt.NDArray[np.float64]:
        """``[B, 3]`` goals of the current episodes (zeros without a task)."""
        return self._table.goal.copy()

    def set_goal(self, goal: npt.ArrayLike) -> None:
        """Replace the goals of the current episodes (``[B, 3]`` finite numbers, table frame;
        the true-simulator planner's copies take their problems' goals this way)."""
        arr = np.asarray(goal, dtype=np.float64)
        if arr.shape != (self.num_envs, 3):
            raise ValueError(f"goal must have shape ({self.num_envs}, 3), got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError("goal must be finite (it holds NaN or infinite values)")
        self._table.goal[:] = arr

    def observation(self) -> npt.NDArray[np.float32]:
        """The current states float32 ``[B, 23]`` (a copy)."""
        return np.array(self._table.rust.observe(), dtype=np.float32)

    @property
    def episode_length(self) -> int:
        """Steps per episode (``horizon``)."""
        return self.horizon

    def reset(
        self, *, seed: int | Any = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """See :meth:`cdl.envs._vector.RustVectorEnv.reset`; a seed also reseeds the skill
        policies of :meth:`policy_actions`.

        ``options["ood_marker_std"] = sigma`` starts out-of-distribution episodes: the markers'
        ``x, y`` are drawn from ``N(0, sigma^2)`` (the OOD states of the prediction protocol and
        of the tasks), for every env (no ``reset_mask`` with it)."""
        options = dict(options or {})
        sigma = tasks.pop_ood_marker_std(options)
        obs, info = super().reset(seed=seed, options=options)
        seeds = self._seeds(seed)
        if seeds is not None:
            self._policies = [
                UniformPolicy(np.random.default_rng([int(s), 1])) for s in seeds.tolist()
            ]
        if sigma is not None:
            state = np.array(self._table.rust.observe())
            draws = self._table._goal_rng.normal(0.0, sigma, size=(self.num_envs, 3, 2))
            state[:, 14:23].reshape(self.num_envs, 3, 3)[..., :2] = draws
            self.set_state(state)
            obs = state.copy() if self.copy else self._obs
            if not self.copy:
                self._obs[:] = state
        return obs, info

    def policy_actions(self, name: str) -> npt.NDArray[np.float32]:
        """``[B, 4]`` actions of the collection policy ``name`` in the current states:
        ``"skills"``, the paper's Uniform skill policy (a new skill uniform over reach, grasp,
        lift, push, open and atomic whenever one ends; restarted at each episode)."""
        if name != "skills":
            raise ValueError(f"policy must be 'skills' (or 'random'), got {name!r}")
        obs = np.asarray(self._table.rust.observe())
        fresh = np.asarray(self._table.rust.elapsed_steps()) == 0
        out = np.empty((self.num_envs, 4), dtype=np.float32)
        for i, policy in enumerate(self._policies):
            if fresh[i]:
                policy.reset()
            out[i] = policy.act(obs[i])
        return out

    def elapsed_steps(self) -> npt.NDArray[np.int64]:
        """Steps taken in each env's current episode ``[B]``."""
        return np.asarray(self._table.rust.elapsed_steps())

    def frame(self, index: int) -> npt.NDArray[np.uint8]:
        """A top view and a side view of env ``index``'s scene (uint8 ``[H, W, 3]``)."""
        from cdl.envs.tabletop.draw import scene_frame

        i = self._env_index(index)
        return scene_frame(np.asarray(self._table.rust.observe())[i])

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        rust = state["_table"].rust
        state["_rust_args"] = (rust.num_envs, rust.episode_length, rust.min_separation)
        state["_rust_snapshot"] = rust.snapshot()
        table = _Core.__new__(_Core)
        table.__dict__.update({k: v for k, v in state["_table"].__dict__.items() if k != "rust"})
        state["_table"] = table
        state.pop("_core", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        num_envs, episode_length, min_separation = state.pop("_rust_args")
        snapshot = state.pop("_rust_snapshot")
        rust = _core.TableTopCore(num_envs, episode_length, min_separation, 0, None)
        rust.restore(*snapshot)
        state["_table"].rust = rust
        state["_core"] = state["_table"]
        self.__dict__.update(state)


def make_single(**kwargs: Any) -> SingleEnv:
    """A single-env ``gymnasium.Env`` (``gymnasium.make("cdl/TableTop-v0", ...)``)."""
    kwargs.pop("num_envs", None)
    render_mode = kwargs.pop("render_mode", None)
    return SingleEnv(TableTopEnv(1, render_mode=render_mode, **kwargs), render_mode=render_mode)
