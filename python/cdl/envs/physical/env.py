"""The physical environment (paper App. C.1.3; Ke et al., 2021), batched in Rust.

A ``width x height`` grid (5 x 5) holds ``N`` objects (5) with distinct weights and, optionally,
``R`` randomly moving distractors (``num_random_objects``, 0) that are heavier than every
controllable object. The state is the ``2 (N + R)`` categorical variables ``obj0.x, obj0.y, ...,
rand0.x, rand0.y, ...`` (``width`` / ``height`` classes). The discrete action
``a = k * 5 + direction``, ``direction`` in ``{stay, -x, +y, +x, -y}``, moves object ``k``:

* into an empty in-grid cell: the object moves;
* into an occupied cell: the occupant is pushed one cell further iff the mover is heavier and the
  occupant's target cell is inside the grid and empty;
* otherwise nothing moves. Moves are atomic: no partial push, no double push, nothing pushed
  out of the grid.

Each step every distractor first takes a uniformly random direction (stay included) under the
same rules, in index order; then the agent's move is applied.

Episodes last ``episode_length`` (100) steps; the last one is ``truncated`` and ``terminated`` is
always False. The goal is the positions of the controllable objects after ``goal_steps`` (30)
uniformly random actions from the reset state; the dense reward is

    r = (width + height - 2) - mean_k (|x_k - gx_k| + |y_k - gy_k|),

and ``info["success"]`` is True when every controllable object is on its goal cell. (The
authors' release lets a pushed object move although the pusher's move then fails, and tests
success as ``reward == 0``; neither is copied here.)

Ground truth: with the distractors' directions ``e`` as exogenous noise a step is a function
``s' = f(s, a, e)``; ``s_i(t) -> s_j(t+1)`` iff two valid states differing only in ``s_i`` give
different ``f_j`` under the same ``a`` and ``e``. :func:`ground_truth` enumerates every
placement, action and ``e`` (in Rust, parallel) when that is feasible and estimates by sampling
otherwise (``GroundTruth.exact`` says which). On the default board the graph is dense, as the
paper argues: every ``s_i(t) -> s_j(t+1)`` and every ``a -> s_j`` exists (see ``docs/envs.md``).

Collection policies: :meth:`PhysicalEnv.scripted_actions` (the paper's scripted policy: pick a
mover and an object to push with it, walk there, push; sometimes drive an object into a wall)
and :meth:`PhysicalEnv.uniform_actions`; :meth:`PhysicalEnv.move_counts` counts pushes,
blocked moves and wall hits.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cdl import _core
from cdl._io import check_allocation
from cdl.envs._checks import int_arg
from cdl.envs._vector import RustVectorEnv, SingleEnv
from cdl.spec import ActionSpec, Variable, VariableSpec

__all__ = [
    "OUTCOMES",
    "GroundTruth",
    "MoveCounts",
    "PhysicalEnv",
    "cache_dir",
    "ground_truth",
    "make_single",
    "physical_variables",
]

OUTCOMES: tuple[str, ...] = tuple(_core.PHYSICAL_OUTCOMES)
"""Outcomes of one attempted move: ``stay``, ``moved``, ``pushed``, ``wall`` (target cell off the
grid), ``blocked_heavier`` (occupant is heavier), ``blocked_double`` (occupant's target cell is
occupied), ``blocked_edge`` (occupant's target cell is off the grid)."""

BLOCKED: tuple[str, ...] = ("wall", "blocked_heavier", "blocked_double", "blocked_edge")
"""The outcomes in which a move was attempted and nothing moved."""


MAX_ENVS = 2**24
"""Largest ``num_envs`` (the memory it needs is also checked against what the process may
allocate, about ``160 + 24 d`` bytes per env for ``d`` state variables)."""

MAX_GOAL_STEPS = 10_000
"""Largest ``goal_steps`` (each reset takes that many random actions per env)."""

MAX_THREADS = 1024
"""Largest ``num_threads`` of a private thread pool."""


def physical_variables(
    width: int = 5, height: int = 5, num_objects: int = 5, num_random_objects: int = 0
) -> VariableSpec:
    """The ``VariableSpec``: ``x`` (``width`` classes) and ``y`` (``height`` classes) of every
    controllable object, then of every random object; ``5 * num_objects`` discrete actions."""
    names = [f"obj{k}" for k in range(num_objects)]
    names += [f"rand{r}" for r in range(num_random_objects)]
    state: list[Variable] = []
    for name in names:
        state.append(Variable(f"{name}.x", "categorical", width))
        state.append(Variable(f"{name}.y", "categorical", height))
    return VariableSpec(state, ActionSpec("discrete", 5 * num_objects))


def _weight_ranks(weights: Sequence[float] | None, num_objects: int) -> list[int] | None:
    """Ranks (0 = lightest) of distinct finite weights, one per controllable object."""
    if weights is None:
        return None
    arr = np.asarray(weights)
    if not np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_:
        raise TypeError(f"weights must be numbers, got dtype {arr.dtype}")
    if arr.shape != (num_objects,):
        raise ValueError(f"weights must have num_objects = {num_objects} entries, got {arr.shape}")
    if not np.isfinite(arr).all() or len(np.unique(arr)) != num_objects:
        raise ValueError(f"weights must be distinct finite numbers, got {arr.tolist()}")
    return np.argsort(np.argsort(arr, kind="stable"), kind="stable").tolist()


def cache_dir() -> Path:
    """Directory of the on-disk ground-truth cache: ``$CDL_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/cdl``, else ``~/.cache/cdl``."""
    if os.environ.get("CDL_CACHE_DIR"):
        return Path(os.environ["CDL_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "cdl"


@dataclass(frozen=True)
class GroundTruth:
    """A ground-truth graph and how it was obtained.

    Attributes:
        graph: bool ``(d, d + 1)``; row = effect, column = cause, last column = the action.
        exact: True for exhaustive enumeration; False for a sampling estimate, which can only
            miss edges (it is a subgraph of the truth).
        transitions: enumerated ``(state, distractor directions, action)`` tuples, or samples.
    """

    graph: npt.NDArray[np.bool_]
    exact: bool
    transitions: int


def ground_truth(
    width: int = 5,
    height: int = 5,
    num_objects: int = 5,
    num_random_objects: int = 0,
    weights: Sequence[float] | None = None,
    *,
    method: str = "auto",
    samples: int | None = None,
    seed: int = 0,
    prune: bool = True,
    cache: bool = True,
) -> GroundTruth:
    """The one-step causal graph of a board (see the module docstring for the definition).

    Args:
        method: ``"exact"`` enumerates every placement x action x distractor move; ``"sample"``
            estimates from ``samples`` random transitions (default
            ``_core.PHYSICAL_DEFAULT_SAMPLES``); ``"auto"`` enumerates when there are at most
            ``_core.PHYSICAL_EXACT_LIMIT`` tuples and samples otherwise.
        prune: skip causes whose column is already full (same result, much faster when dense).
        cache: with ``method="auto"`` and ``prune``, read / write the result under
            :func:`cache_dir` (it is always cached in memory for the process).
    """
    num_objects = int_arg("num_objects", num_objects, 1)
    if method not in ("auto", "exact", "sample"):
        raise ValueError(f"method must be 'auto', 'exact' or 'sample', got {method!r}")
    if samples is not None and method != "sample":
        raise ValueError("samples is only used with method='sample'")
    n_samples = (
        _core.PHYSICAL_DEFAULT_SAMPLES if samples is None else int_arg("samples", samples, 1)
    )
    graph, exact, transitions = _core.physical_ground_truth(
        int_arg("width", width, 2),
        int_arg("height", height, 2),
        num_objects,
        int_arg("num_random_objects", num_random_objects, 0),
        _weight_ranks(weights, num_objects),
        method,
        n_samples,
        int_arg("seed", seed, 0),
        bool(prune),
        str(cache_dir()) if cache else None,
    )
    return GroundTruth(graph=graph, exact=bool(exact), transitions=int(transitions))


@dataclass(frozen=True)
class MoveCounts:
    """Counts of move outcomes (keys of :data:`OUTCOMES`) of the agent and of the distractors."""

    agent: dict[str, int]
    random: dict[str, int]

    @property
    def pushes(self) -> int:
        """Successful agent pushes."""
        return self.agent["pushed"]

    @property
    def blocked(self) -> int:
        """Agent moves that moved nothing (wall, heavier occupant, double push, push off grid)."""
        return sum(self.agent[k] for k in BLOCKED)

    @property
    def wall_hits(self) -> int:
        """Agent moves into the grid's border."""
        return self.agent["wall"]

    @property
    def total(self) -> int:
        """All agent moves (steps that were not autoresets)."""
        return sum(self.agent.values())


class PhysicalEnv(RustVectorEnv):
    """``num_envs`` physical environments stepped together in Rust (a gymnasium ``VectorEnv``).

    Args:
        num_envs: batch size ``B`` (at most :data:`MAX_ENVS`, and what fits in memory: the
            error gives the size needed).
        width, height: grid size (paper: 5 x 5).
        num_objects: controllable objects ``N`` (paper: 5).
        num_random_objects: randomly moving distractors, heavier than every controllable object.
        weights: distinct weights of the controllable objects (only their order matters);
            None means object ``k`` is the ``k``-th lightest.
        seed: env ``i`` starts from ``seed + i`` (its dynamics and its policy streams); at most
            ``2**32 - 1``, so ``seed + i`` never wraps.
        episode_length: steps per episode (100).
        goal_steps: random actions that make the goal (30; at most :data:`MAX_GOAL_STEPS`).
        num_threads: a private thread pool of this size (at most :data:`MAX_THREADS`); None uses
            rayon's global pool (sized by ``RAYON_NUM_THREADS``). Results never depend on it.
        copy: return fresh arrays (True) or the env's own buffers (False, the fast path; they
            are overwritten by the next call).

    Observations are float32 ``[B, 2 (N + R)]``, actions int64 ``[B]`` in ``[0, 5N)``; see
    :mod:`cdl.envs._vector` for the autoreset convention. ``info["success"]`` is bool ``[B]``.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (gymnasium declares an instance attribute)
        **RustVectorEnv.metadata,
        "render_modes": ["rgb_array"],
        "render_fps": 4,
    }

    def __init__(
        self,
        num_envs: int = 1,
        width: int = 5,
        height: int = 5,
        num_objects: int = 5,
        num_random_objects: int = 0,
        weights: Sequence[float] | None = None,
        seed: int = 0,
        episode_length: int = 100,
        *,
        goal_steps: int = 30,
        num_threads: int | None = None,
        copy: bool = True,
        render_mode: str | None = None,
    ) -> None:
        num_objects = int_arg("num_objects", num_objects, 1)
        num_random_objects = int_arg("num_random_objects", num_random_objects, 0)
        num_envs = int_arg("num_envs", num_envs, 1, 2**64 - 1)
        d = 2 * (num_objects + num_random_objects)
        check_allocation(
            "num_envs",
            num_envs,
            num_envs * (160 + 24 * d),
            f"the state of {d} variables per env",
            MAX_ENVS,
        )
        core = _core.PhysicalCore(
            num_envs,
            int_arg("width", width, 2),
            int_arg("height", height, 2),
            num_objects,
            num_random_objects,
            _weight_ranks(weights, num_objects),
            int_arg("seed", seed, 0),
            int_arg("episode_length", episode_length, 1),
            int_arg("goal_steps", goal_steps, 0, MAX_GOAL_STEPS),
            None if num_threads is None else int_arg("num_threads", num_threads, 1, MAX_THREADS),
        )
        self._phys = core
        self.seed = int(seed)
        self._success = np.zeros(core.num_envs, dtype=np.bool_)
        self._all = np.ones(core.num_envs, dtype=np.bool_)
        self._actions = np.zeros(core.num_envs, dtype=np.int64)
        variables = physical_variables(width, height, num_objects, num_random_objects)
        super().__init__(core, variables, copy=copy, render_mode=render_mode)

    # --- properties ---------------------------------------------------------------------------

    @property
    def width(self) -> int:
        return int(self._phys.width)

    @property
    def height(self) -> int:
        return int(self._phys.height)

    @property
    def num_objects(self) -> int:
        return int(self._phys.num_objects)

    @property
    def num_random_objects(self) -> int:
        return int(self._phys.num_random_objects)

    @property
    def weights(self) -> tuple[int, ...]:
        """Weight ranks of all objects (controllable, then random; higher is heavier)."""
        return tuple(self._phys.weights)

    @property
    def episode_length(self) -> int:
        return int(self._phys.episode_length)

    @property
    def goal_steps(self) -> int:
        return int(self._phys.goal_steps)

    @property
    def goal(self) -> npt.NDArray[np.int64]:
        """Goal cells int64 ``[B, 2N]`` (``x, y`` of every controllable object; a copy)."""
        return self._phys.goals()

    def set_goal(self, goal: npt.ArrayLike) -> None:
        """Replace the goal cells (int ``[B, 2N]``: ``x`` in ``[0, width)``, ``y`` in
        ``[0, height)``, distinct cells per env)."""
        arr = np.asarray(goal)
        if not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"goal must be an integer array, got dtype {arr.dtype}")
        shape = (self.num_envs, 2 * self.num_objects)
        if arr.shape != shape:
            raise ValueError(f"goal must have shape {shape}, got {arr.shape}")
        self._phys.set_goals(np.ascontiguousarray(arr, dtype=np.int64))

    @property
    def success(self) -> npt.NDArray[np.bool_]:
        """Whether every controllable object of each env is on its goal cell, bool ``[B]``."""
        out = np.zeros(self.num_envs, dtype=np.bool_)
        self._phys.success(out)
        return out

    @property
    def elapsed_steps(self) -> npt.NDArray[np.int64]:
        """Steps taken in the current episode of each env, int64 ``[B]``."""
        return self._phys.elapsed_steps()

    def observation(self) -> npt.NDArray[np.float32]:
        """The current observations float32 ``[B, d]`` (a copy)."""
        return self._phys.observe()

    # --- gymnasium API: add info["success"] ---------------------------------------------------

    def _info(self) -> dict[str, Any]:
        self._phys.success(self._success)
        success = self._success.copy() if self.copy else self._success
        return {"success": success, "_success": self._all}

    def reset(
        self,
        *,
        seed: int | Sequence[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        obs, _ = super().reset(seed=seed, options=options)
        return obs, self._info()

    def step(
        self, actions: npt.ArrayLike
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float64],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
        dict[str, Any],
    ]:
        obs, reward, terminated, truncated, _ = super().step(actions)
        return obs, reward, terminated, truncated, self._info()

    # --- collection policies ------------------------------------------------------------------

    def policy_actions(
        self, policy: str = "scripted", out: npt.NDArray[np.int64] | None = None
    ) -> npt.NDArray[np.int64]:
        """Actions int64 ``[B]`` of a collection policy for the current states: ``"scripted"``
        (the paper's interaction policy, see ``docs/envs.md``) or ``"uniform"``. Each env's
        policy has its own random stream (seeded with the env), so it never perturbs the
        dynamics. ``out`` (C-contiguous int64 ``[B]``) is filled and returned if given."""
        if policy not in ("scripted", "uniform"):
            raise ValueError(f"policy must be 'scripted' or 'uniform', got {policy!r}")
        if out is None:
            out = np.empty(self.num_envs, dtype=np.int64)
        elif not (
            isinstance(out, np.ndarray)
            and out.dtype == np.int64
            and out.shape == (self.num_envs,)
            and out.flags.c_contiguous
        ):
            raise ValueError(f"out must be a C-contiguous int64 array of shape ({self.num_envs},)")
        self._phys.policy_actions(policy, out)
        return out

    def scripted_actions(self, out: npt.NDArray[np.int64] | None = None) -> npt.NDArray[np.int64]:
        """``policy_actions("scripted", out)``."""
        return self.policy_actions("scripted", out)

    def uniform_actions(self, out: npt.NDArray[np.int64] | None = None) -> npt.NDArray[np.int64]:
        """``policy_actions("uniform", out)``."""
        return self.policy_actions("uniform", out)

    def move_counts(self) -> MoveCounts:
        """Move outcomes summed over envs since construction or :meth:`clear_move_counts`
        (steps that only autoreset an env are not moves)."""
        counts = self._phys.move_counts()
        agent = dict(zip(OUTCOMES, counts[0].tolist(), strict=True))
        return MoveCounts(agent=agent, random=dict(zip(OUTCOMES, counts[1].tolist(), strict=True)))

    def clear_move_counts(self) -> None:
        self._phys.clear_counts()

    # --- ground truth -------------------------------------------------------------------------

    def ground_truth(self, **kwargs: Any) -> GroundTruth:
        """:func:`ground_truth` of this env's board (keyword arguments as there)."""
        ranks = list(self.weights[: self.num_objects])
        return ground_truth(
            self.width, self.height, self.num_objects, self.num_random_objects, ranks, **kwargs
        )

    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        """The one-step causal graph ``(d, d + 1)`` (row = effect, column = cause, last column =
        action): exact by enumeration when feasible; otherwise a sampling estimate, with a
        warning."""
        truth = self.ground_truth()
        if not truth.exact:
            warnings.warn(
                f"the physical ground truth of this board is a sampling estimate from "
                f"{truth.transitions} transitions (enumeration is infeasible)",
                stacklevel=2,
            )
        return truth.graph

    # --- copies ------------------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        """The state to pickle or copy: the board, the settings and the exact dynamic state of
        every env (random streams and the scripted policy's state included), so that a copy
        (``copy.deepcopy``, ``pickle``) steps and acts exactly as the original from here on."""
        return {
            "settings": {
                "num_envs": self.num_envs,
                "width": self.width,
                "height": self.height,
                "num_objects": self.num_objects,
                "num_random_objects": self.num_random_objects,
                "weights": self.weights[: self.num_objects],
                "seed": self.seed,
                "episode_length": self.episode_length,
                "goal_steps": self.goal_steps,
                "copy": self.copy,
                "render_mode": self.render_mode,
            },
            "reset_once": self._reset_once,
            "snapshot": self._phys.snapshot(),
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        env = PhysicalEnv(**state["settings"])
        self.__dict__.update(env.__dict__)
        self._reset_once = state["reset_once"]
        self._phys.restore(*state["snapshot"])
        self._obs[:] = self._phys.observe()

    def frame(self, index: int) -> npt.NDArray[np.uint8]:
        """A uint8 ``[H, W, 3]`` picture of env ``index``: the grid, the objects (controllable
        ones in their own hue, darker when heavier; random ones grey) and the goal cells
        outlined (:mod:`cdl.envs._render`)."""
        from cdl.envs._render import physical_frame

        i = self._env_index(index)
        return physical_frame(
            self._phys.observe()[i],
            self.goal[i],
            self.width,
            self.height,
            self.num_objects,
            self.weights,
        )

    def __repr__(self) -> str:
        return (
            f"PhysicalEnv(num_envs={self.num_envs}, width={self.width}, height={self.height}, "
            f"num_objects={self.num_objects}, num_random_objects={self.num_random_objects}, "
            f"seed={self.seed})"
        )


def make_single(**kwargs: Any) -> SingleEnv:
    """Entry point of ``gymnasium.make("cdl/Physical-v0", ...)``: one env as a gymnasium
    ``Env`` (keyword arguments as for :class:`PhysicalEnv`, without ``num_envs``)."""
    render_mode = kwargs.pop("render_mode", None)
    if "num_envs" in kwargs:
        raise TypeError("gymnasium.make builds one env; use gymnasium.make_vec for num_envs")
    return SingleEnv(PhysicalEnv(num_envs=1, **kwargs), render_mode=render_mode)
