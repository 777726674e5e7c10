"""The chemical environment (paper Sec. 4.1, App. C.1.1), batched in Rust.

``N`` objects each have a color ``color_j`` in ``0 .. C-1`` and a position ``(x_j, y_j)``; the
state is the ``3N`` variables ``obj0.color, obj0.x, obj0.y, obj1.color, ...``. A causal DAG over
the objects and one random MLP per object (the conditional probability tables) define the
mechanism. The discrete action ``a = k * C + c`` sets object ``k`` to color ``c``; then every
descendant ``m`` of ``k`` is resampled, in topological order, from

    p(color_m | pa(m)) = softmax(W2_m relu(W1_m (mask_m * onehot(colors)) + b1_m) + b2_m)

using the newest colors of its parents (``W1_m`` is ``[4N, N*C]``, ``W2_m`` is ``[C, 4N]``,
torch's Linear layout; default init from the seed: orthogonal weights with gain 3, biases
``U(-0.2, 0.2)``). Positions are redrawn i.i.d. from ``N(0, position_std^2)`` every step (the
paper's ``N(0, 1e-4)``) and depend on nothing.

Reset: every root (an object without parents) gets a uniform color, the others are sampled from
their MLPs in topological order. The goal colors come from ``goal_interventions`` (10) random
interventions applied to a copy of the reset state; the dense reward is the fraction of objects
whose color equals the goal. Episodes last ``episode_length`` (50) steps, the last one is
``truncated``; ``terminated`` is always False.

Exact one-step ground truth: an intervention propagates within one step, so ``color_j(t+1)``
depends on ``color_i(t)`` (``i != j``) iff some intervened ``k`` has ``j`` among its descendants
and ``i``, outside ``{k} U desc(k)``, is a parent of a resampled node on a path from ``k`` to
``j`` (``j`` included). In a chain no cross edge exists; in ``full`` the edge ``i -> j`` exists
iff ``i <= j - 2``; in a collider every DAG edge exists. Every color depends on the action and on
itself; positions have only their diagonal (Assumption A3).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from cdl import _core
from cdl._io import check_allocation
from cdl.envs._checks import int_arg
from cdl.envs._vector import RustVectorEnv, SingleEnv, make_single_env
from cdl.spec import ActionSpec, Variable, VariableSpec

__all__ = ["GRAPH_NAMES", "ChemicalEnv", "chemical_variables", "make_single"]

GRAPH_NAMES = ("chain", "collider", "full", "tree", "jungle", "bidiag", "fork", "random")
"""Named DAG families; each works for any ``num_objects`` (``"chain10"`` etc. also accepted)."""

_PARAM_KEYS = ("w1", "b1", "w2", "b2", "dag")


def chemical_variables(num_objects: int, num_colors: int) -> VariableSpec:
    """The ``VariableSpec`` of the chemical env: per object a categorical color and x, y."""
    state: list[Variable] = []
    for j in range(num_objects):
        state.append(Variable(f"obj{j}.color", "categorical", num_colors))
        state.append(Variable(f"obj{j}.x", "continuous"))
        state.append(Variable(f"obj{j}.y", "continuous"))
    return VariableSpec(state, ActionSpec("discrete", num_objects * num_colors))


MAX_PARAMETERS = 2**28
"""Cap on the CPT weights ``4 N^3 C`` (1 GiB of float32): larger sizes are rejected up front."""


MAX_ENVS = 2**24
"""Largest ``num_envs`` (the memory it needs is also checked against what the process may
allocate, about ``160 + 24 d`` bytes per env for ``d = 3N`` state variables)."""

MAX_GOAL_INTERVENTIONS = 10_000
"""Largest ``goal_interventions`` (each reset applies that many interventions per env)."""

MAX_THREADS = 1024
"""Largest ``num_threads`` of a private thread pool."""

MAX_STD = 1e12
"""Largest ``position_std`` / ``ood_position_std``: draws (and their squares, in the models'
statistics) stay finite in float32."""


def _envs_arg(num_envs: Any) -> int:
    return int_arg("num_envs", num_envs, 1, 2**64 - 1)


def _check_env_memory(num_envs: int, num_objects: int) -> None:
    d = 3 * num_objects
    check_allocation(
        "num_envs",
        num_envs,
        num_envs * (160 + 24 * d),
        f"the state of {d} variables per env",
        MAX_ENVS,
    )


def _std_arg(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not (np.isfinite(value) and 0 <= value <= MAX_STD):
        raise ValueError(f"{name} must be a finite number in [0, {MAX_STD:g}], got {value}")
    return value


def _optional_std(name: str, value: Any) -> float | None:
    return None if value is None else _std_arg(name, value)


def _threads_arg(num_threads: int | None) -> int | None:
    if num_threads is None:
        return None
    return int_arg("num_threads", num_threads, 1, MAX_THREADS)


class ChemicalEnv(RustVectorEnv):
    """``num_envs`` chemical environments stepped together in Rust (a gymnasium ``VectorEnv``).

    Args:
        num_envs: batch size ``B``.
        num_objects: ``N`` (paper: 10).
        num_colors: ``C`` (paper: 5).
        graph: the object DAG: a name from :data:`GRAPH_NAMES`, a mini-language string
            (``"{0-3}->4"``, ``"0->1->3,0->2"``: sets with ranges, chains joined by commas;
            between two sets only lower -> higher pairs are linked), or an ``(N, N)`` bool
            adjacency matrix (row = child, column = parent). ``"random"`` draws one from ``seed``.
        seed: seeds the DAG (for ``"random"``), the CPT MLPs and the envs (env ``i`` starts
            from ``seed + i``; at most ``2**64 - num_envs``, so ``seed + i`` never wraps).
        position_std: std of the i.i.d. Gaussian positions (paper 0.01; the release uses 1).
        episode_length: steps per episode.
        ood_position_std: if set, positions are drawn with this std instead (out-of-distribution
            evaluation, the paper uses up to 1000); also settable later as an attribute or with
            ``reset(options={"ood_position_std": ...})``.
        goal_interventions: random interventions that make the goal (paper: 10).
        num_threads: a private thread pool of this size; None uses rayon's global pool (sized by
            ``RAYON_NUM_THREADS``). Results never depend on it.
        copy: return fresh arrays (True) or the env's own buffers (False, the fast path; they
            are overwritten by the next call).

    Observations are float32 ``[B, 3N]``, actions int64 ``[B]``; see :mod:`cdl.envs._vector`
    for the autoreset convention.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (gymnasium declares an instance attribute)
        **RustVectorEnv.metadata,
        "render_modes": ["rgb_array"],
        "render_fps": 4,
    }

    def __init__(
        self,
        num_envs: int = 1,
        num_objects: int = 10,
        num_colors: int = 5,
        graph: str | npt.ArrayLike = "full",
        seed: int = 0,
        position_std: float = 0.01,
        episode_length: int = 50,
        *,
        ood_position_std: float | None = None,
        goal_interventions: int = 10,
        num_threads: int | None = None,
        copy: bool = True,
        render_mode: str | None = None,
        _core_env: Any = None,
    ) -> None:
        if _core_env is None:
            num_envs = _envs_arg(num_envs)
            num_objects = int_arg("num_objects", num_objects, 1)
            num_colors = int_arg("num_colors", num_colors, 2)
            if 4 * num_objects**3 * num_colors > MAX_PARAMETERS:
                raise ValueError(
                    f"num_objects={num_objects} with num_colors={num_colors} needs "
                    f"4 N^3 C = {4 * num_objects**3 * num_colors:,} CPT weights, more than "
                    f"{MAX_PARAMETERS:,}"
                )
            _check_env_memory(num_envs, num_objects)
            seed = int_arg("seed", seed, 0, 2**64 - num_envs)
            text, adjacency = self._graph_arg(graph, num_objects)
            _core_env = _core.ChemicalCore(
                num_envs,
                num_objects,
                num_colors,
                text,
                adjacency,
                seed,
                _std_arg("position_std", position_std),
                _optional_std("ood_position_std", ood_position_std),
                int_arg("episode_length", episode_length, 1),
                int_arg("goal_interventions", goal_interventions, 0, MAX_GOAL_INTERVENTIONS),
                _threads_arg(num_threads),
            )
        self._chem = _core_env
        self.graph = graph if isinstance(graph, str) else "custom"
        self.seed = seed
        super().__init__(
            _core_env,
            chemical_variables(_core_env.num_objects, _core_env.num_colors),
            copy=copy,
            render_mode=render_mode,
        )

    @staticmethod
    def _graph_arg(graph: Any, n: int) -> tuple[str | None, npt.NDArray[np.bool_] | None]:
        if isinstance(graph, str):
            return graph, None
        adj = np.asarray(graph)
        if adj.dtype != np.bool_:
            if not np.issubdtype(adj.dtype, np.number) or not np.isin(adj, (0, 1)).all():
                raise ValueError("graph must be a name, a mini-language string or a 0/1 matrix")
            adj = adj.astype(np.bool_)
        if adj.shape != (n, n):
            raise ValueError(f"graph adjacency must have shape ({n}, {n}), got {adj.shape}")
        return None, np.ascontiguousarray(adj)

    @classmethod
    def from_params(
        cls,
        params: Mapping[str, npt.ArrayLike],
        num_envs: int = 1,
        seed: int = 0,
        position_std: float = 0.01,
        episode_length: int = 50,
        *,
        ood_position_std: float | None = None,
        goal_interventions: int = 10,
        num_threads: int | None = None,
        copy: bool = True,
    ) -> ChemicalEnv:
        """An env from CPT parameters (as returned by :meth:`export_params`, e.g. loaded with
        ``np.load``): ``w1 [N, 4N, N*C]``, ``b1 [N, 4N]``, ``w2 [N, C, 4N]``, ``b2 [N, C]`` (torch
        Linear layout) and ``dag [N, N]`` (row = child). ``seed`` seeds the envs only."""
        missing = [k for k in _PARAM_KEYS if k not in params]
        if missing:
            raise ValueError(f"params is missing {missing} (needs {list(_PARAM_KEYS)})")
        num_envs = _envs_arg(num_envs)
        arrays: dict[str, npt.NDArray[Any]] = {}
        for key in _PARAM_KEYS:
            a = np.asarray(params[key])
            want = np.bool_ if key == "dag" else np.float32
            if key == "dag" and a.dtype != np.bool_:
                if not np.isin(a, (0, 1)).all():
                    raise ValueError("params['dag'] must be a 0/1 matrix")
            elif key != "dag" and not np.issubdtype(a.dtype, np.number):
                raise TypeError(f"params[{key!r}] must be numeric, got dtype {a.dtype}")
            ndim = 3 if key in ("w1", "w2") else 2
            if a.ndim != ndim:
                raise ValueError(f"params[{key!r}] must have {ndim} dimensions, got {a.shape}")
            arrays[key] = np.ascontiguousarray(a, dtype=want)
        n, c = arrays["dag"].shape[0], arrays["w2"].shape[1]
        if arrays["dag"].shape != (n, n):
            raise ValueError(f"params['dag'] must be square [N, N], got {arrays['dag'].shape}")
        shapes = {"w1": (n, 4 * n, n * c), "b1": (n, 4 * n), "w2": (n, c, 4 * n), "b2": (n, c)}
        for key, shape in shapes.items():
            if arrays[key].shape != shape:
                raise ValueError(
                    f"{key} must have shape {list(shape)} (N = {n} objects from the dag, "
                    f"C = {c} colors from w2), got {list(arrays[key].shape)}"
                )
        _check_env_memory(num_envs, n)
        core = _core.ChemicalCore.from_params(
            arrays["w1"],
            arrays["b1"],
            arrays["w2"],
            arrays["b2"],
            arrays["dag"],
            num_envs,
            int_arg("seed", seed, 0, 2**64 - num_envs),
            _std_arg("position_std", position_std),
            _optional_std("ood_position_std", ood_position_std),
            int_arg("episode_length", episode_length, 1),
            int_arg("goal_interventions", goal_interventions, 0, MAX_GOAL_INTERVENTIONS),
            _threads_arg(num_threads),
        )
        return cls(graph="custom", seed=seed, copy=copy, _core_env=core)

    # --- properties ---------------------------------------------------------------------------

    @property
    def num_objects(self) -> int:
        return int(self._chem.num_objects)

    @property
    def num_colors(self) -> int:
        return int(self._chem.num_colors)

    @property
    def position_std(self) -> float:
        return float(self._chem.position_std)

    @property
    def episode_length(self) -> int:
        return int(self._chem.episode_length)

    @property
    def ood_position_std(self) -> float | None:
        """Std of the positions drawn from now on instead of ``position_std`` (None: unset)."""
        return self._chem.ood_position_std

    @ood_position_std.setter
    def ood_position_std(self, value: float | None) -> None:
        self._chem.ood_position_std = _optional_std("ood_position_std", value)

    @property
    def goal(self) -> npt.NDArray[np.int64]:
        """Goal colors, int64 ``[B, N]`` (a copy)."""
        return self._chem.goals()

    def set_goal(self, goal: npt.ArrayLike) -> None:
        """Replace the goal colors (int ``[B, N]``, each in ``[0, C)``)."""
        arr = np.asarray(goal)
        if not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"goal must be an integer array, got dtype {arr.dtype}")
        shape = (self.num_envs, self.num_objects)
        if arr.shape != shape:
            raise ValueError(f"goal must have shape {shape}, got {arr.shape}")
        self._chem.set_goals(np.ascontiguousarray(arr, dtype=np.int64))

    @property
    def elapsed_steps(self) -> npt.NDArray[np.int64]:
        """Steps taken in the current episode of each env, int64 ``[B]``."""
        return self._chem.elapsed_steps()

    def observation(self) -> npt.NDArray[np.float32]:
        """The current observations float32 ``[B, 3N]`` (a copy)."""
        return self._chem.observe()

    def dag(self) -> npt.NDArray[np.bool_]:
        """The object DAG, bool ``(N, N)``, row = child, column = parent."""
        return self._chem.dag()

    def export_params(self) -> dict[str, npt.NDArray[Any]]:
        """CPT parameters ``w1 [N, 4N, N*C]``, ``b1 [N, 4N]``, ``w2 [N, C, 4N]``, ``b2 [N, C]``
        (float32, torch Linear layout) and ``dag [N, N]`` (bool): everything
        :meth:`from_params` needs to rebuild this mechanism (save with ``np.savez``)."""
        return dict(zip(_PARAM_KEYS, self._chem.export_params(), strict=True))

    # --- copies ------------------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        """The state to pickle or copy: the mechanism (:meth:`export_params`), the settings and
        the exact dynamic state of every env, random streams included, so that a copy
        (``copy.deepcopy``, ``pickle``) steps exactly as the original does from here on."""
        core = self._chem
        return {
            "params": self.export_params(),
            "settings": {
                "num_envs": self.num_envs,
                "seed": self.seed,
                "position_std": core.position_std,
                "episode_length": core.episode_length,
                "ood_position_std": core.ood_position_std,
                "goal_interventions": core.goal_interventions,
                "copy": self.copy,
            },
            "graph": self.graph,
            "render_mode": self.render_mode,
            "reset_once": self._reset_once,
            "snapshot": core.snapshot(),
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        env = ChemicalEnv.from_params(state["params"], **state["settings"])
        self.__dict__.update(env.__dict__)
        self.graph = state["graph"]
        self.render_mode = state["render_mode"]
        self._reset_once = state["reset_once"]
        self._chem.restore(*state["snapshot"])
        self._obs[:] = self._chem.observe()

    def frame(self, index: int) -> npt.NDArray[np.uint8]:
        """A uint8 ``[H, W, 3]`` picture of env ``index``: one tile per object in its colour,
        the goal colour under it, a white frame where they agree (:mod:`cdl.envs._render`)."""
        from cdl.envs._render import chemical_frame

        i = self._env_index(index)
        return chemical_frame(self.observation()[i, 0::3], self.goal[i])

    def _apply_reset_options(self, options: dict[str, Any]) -> None:
        if "ood_position_std" in options:
            self.ood_position_std = options.pop("ood_position_std")

    def __repr__(self) -> str:
        return (
            f"ChemicalEnv(num_envs={self.num_envs}, num_objects={self.num_objects}, "
            f"num_colors={self.num_colors}, graph={self.graph!r}, seed={self.seed})"
        )


def make_single(**kwargs: Any) -> SingleEnv:
    """Entry point of ``gymnasium.make("cdl/Chemical-v0", ...)``: one env as a gymnasium
    ``Env`` (keyword arguments as for :class:`ChemicalEnv`, without ``num_envs``)."""
    return make_single_env(ChemicalEnv, **kwargs)
