"""Generic gymnasium face of a Rust-batched environment.

Every Rust environment of cdl (chemical, physical) is one *core* object from :mod:`cdl._core`
that simulates ``B = num_envs`` independent copies in struct-of-arrays form and writes its
results into numpy buffers owned by Python. :class:`RustVectorEnv` turns such a core into a
:class:`gymnasium.vector.VectorEnv`; :class:`SingleEnv` turns a ``num_envs=1`` vector env into a
:class:`gymnasium.Env` for ``gymnasium.make`` (it passes ``gymnasium.utils.env_checker.check_env``).

Conventions (shared by all cdl environments):

* Observations are float32 ``[B, d]`` in the order of ``env.variables`` (a
  :class:`cdl.spec.VariableSpec`); categorical values are stored as float class indices.
* Discrete actions are int64 ``[B]``, continuous actions float32 ``[B, n]``.
* Autoreset follows gymnasium's NEXT_STEP mode: after a step that returns ``terminated`` or
  ``truncated`` for env ``i``, the next ``step`` ignores env ``i``'s action, resets it and returns
  its first observation with reward 0 and both flags False. The observation returned together
  with the flag is always the true successor state.
* ``set_state(obs)`` puts every env into a given state and starts a fresh episode from it.
* Two seeds: the constructor's ``seed`` fixes the mechanism (and the streams of the envs until
  their first reset); ``reset(seed=...)`` seeds the envs' random streams. A first ``reset()``
  without a seed draws them from fresh entropy (gymnasium's convention).
* ``ground_truth_graph()`` is the exact one-step graph ``(d, d + 1)`` (row = effect, column =
  cause, last column = the action), diagonal included (Assumption A3).

The core protocol (:class:`BatchedCore`) is what a Rust engine implements; the core validates
action values (e.g. the range of discrete actions) itself and raises ``ValueError`` naming the env
index, so that the hot path does no per-element work in Python.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import gymnasium
import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cdl.spec import VariableSpec

__all__ = [
    "BatchedCore",
    "RustVectorEnv",
    "SingleEnv",
    "action_space",
    "make_single_env",
    "observation_space",
]


class BatchedCore(Protocol):
    """The interface a Rust engine object offers to :class:`RustVectorEnv`.

    All methods write into the given buffers in place (no allocation per call). ``obs`` is float32
    ``[B, d]`` C-contiguous, ``reward`` float64 ``[B]``, ``terminated``/``truncated`` bool ``[B]``.
    """

    @property
    def num_envs(self) -> int: ...

    def reset(
        self,
        obs: npt.NDArray[np.float32],
        seeds: npt.NDArray[np.uint64] | None,
        mask: npt.NDArray[np.bool_] | None,
    ) -> None:
        """Reset the envs selected by ``mask`` (all if None); reseed env ``i`` with ``seeds[i]``
        first when seeds are given; write the current observation of every env into ``obs``."""

    def step(
        self,
        actions: npt.NDArray[Any],
        obs: npt.NDArray[np.float32],
        reward: npt.NDArray[np.float64],
        terminated: npt.NDArray[np.bool_],
        truncated: npt.NDArray[np.bool_],
    ) -> None:
        """One step of every env with NEXT_STEP autoreset; ValueError naming the env index for an
        invalid action (then no env has moved)."""

    def set_state(self, obs: npt.NDArray[np.float32]) -> None:
        """Put env ``i`` into state ``obs[i]`` and start a fresh episode there."""

    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        """The exact one-step graph ``(d, d + 1)``."""


def observation_space(variables: VariableSpec) -> spaces.Box:
    """Single-env observation space: categorical variables in ``[0, C - 1]``, continuous ones
    unbounded, all float32."""
    low = np.array([0.0 if v.is_categorical else -np.inf for v in variables], dtype=np.float32)
    high = np.array(
        [v.num_classes - 1 if v.is_categorical else np.inf for v in variables], dtype=np.float32
    )
    return spaces.Box(low=low, high=high, dtype=np.float32)


def action_space(variables: VariableSpec) -> spaces.Space[Any]:
    """Single-env action space: ``Discrete(n)`` or a float32 ``Box(low, high, (n,))``."""
    a = variables.action
    if a.is_discrete:
        return spaces.Discrete(a.n)
    return spaces.Box(low=a.low, high=a.high, shape=(a.n,), dtype=np.float32)


class RustVectorEnv(VectorEnv):
    """A gymnasium ``VectorEnv`` backed by a Rust :class:`BatchedCore`.

    Subclasses build the core and call ``super().__init__(core, variables, copy=copy)``; they may
    override :meth:`_apply_reset_options` to accept extra ``reset(options=...)`` keys.

    Args:
        core: the Rust engine (``core.num_envs`` copies).
        variables: state variables and action of one env.
        copy: if True (default), ``reset``/``step`` return fresh arrays. If False they return the
            env's own buffers, which the next call overwrites (the zero-allocation fast path).
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (gymnasium declares an instance attribute)
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }

    def __init__(
        self,
        core: BatchedCore,
        variables: VariableSpec,
        *,
        copy: bool = True,
        render_mode: str | None = None,
    ) -> None:
        modes = self.metadata.get("render_modes", [])
        if render_mode is not None and render_mode not in modes:
            raise ValueError(f"render_mode must be None or one of {modes}, got {render_mode!r}")
        self.render_mode = render_mode
        self._core = core
        self._variables = variables
        self.num_envs = int(core.num_envs)
        self.copy = bool(copy)
        self.single_observation_space = observation_space(variables)
        self.single_action_space = action_space(variables)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        b, d = self.num_envs, len(variables)
        self._obs = np.zeros((b, d), dtype=np.float32)
        self._reward = np.zeros(b, dtype=np.float64)
        self._terminated = np.zeros(b, dtype=np.bool_)
        self._truncated = np.zeros(b, dtype=np.bool_)
        self._discrete = variables.action.is_discrete
        self._action_shape: tuple[int, ...] = (b,) if self._discrete else (b, variables.action.n)
        cat = [i for i, v in enumerate(variables) if v.is_categorical]
        self._cat_index = np.array(cat, dtype=np.int64)
        self._cat_classes = np.array([variables[i].num_classes for i in cat], dtype=np.float64)
        self._reset_once = False
        self._core.reset(self._obs, None, None)

    # --- metadata ---------------------------------------------------------------------------

    @property
    def variables(self) -> VariableSpec:
        """Names and kinds of the state variables and the action (models build from this)."""
        return self._variables

    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        """The exact one-step causal graph ``(d, d + 1)``: row = effect, column = cause, last
        column = action; diagonal present (Assumption A3)."""
        return self._core.ground_truth_graph()

    # --- gymnasium API ----------------------------------------------------------------------

    def reset(
        self,
        *,
        seed: int | Sequence[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """Reset the envs (all, or those of ``options["reset_mask"]``).

        ``seed`` may be an int (env ``i`` gets ``seed + i``, as in gymnasium) or one seed per env.
        Without a seed the envs continue their random streams, except at the first reset: an
        env never reset with a seed draws fresh entropy from the operating system then
        (gymnasium's convention), so unseeded copies do not repeat each other. The mechanism
        (chemical: the DAG and CPTs) stays the one the constructor's ``seed`` fixed.
        """
        if seed is None and not self._reset_once:
            entropy = np.random.SeedSequence().generate_state(1, np.uint64)[0]
            seed = int(entropy >> np.uint64(2))  # far from 2**64 - num_envs: seed + i never wraps
        self._reset_once = True
        seeds = self._seeds(seed)
        if seeds is not None:
            super().reset(seed=int(seeds[0]))
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is not None:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                    f"got dtype {mask.dtype} and shape {mask.shape}"
                )
            mask = np.ascontiguousarray(mask)
        self._apply_reset_options(options)
        if options:
            raise ValueError(f"unknown reset options: {sorted(options)}")
        self._core.reset(self._obs, seeds, mask)
        return (self._obs.copy() if self.copy else self._obs), {}

    def step(
        self, actions: npt.ArrayLike
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float64],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
        dict[str, Any],
    ]:
        """Step every env; see the module docstring for the NEXT_STEP autoreset convention."""
        if not (
            type(actions) is np.ndarray
            and actions.shape == self._action_shape
            and actions.dtype == (np.int64 if self._discrete else np.float32)
            and actions.flags.c_contiguous
        ):
            actions = self._convert_actions(actions)
        self._core.step(actions, self._obs, self._reward, self._terminated, self._truncated)
        if self.copy:
            return (
                self._obs.copy(),
                self._reward.copy(),
                self._terminated.copy(),
                self._truncated.copy(),
                {},
            )
        return self._obs, self._reward, self._terminated, self._truncated, {}

    def set_state(self, obs: npt.ArrayLike) -> None:
        """Put env ``i`` into state ``obs[i]`` (float ``[B, d]``) and start a fresh episode there.

        Raises ValueError for a wrong shape, a non-finite value or a categorical value that is not
        an integer in ``[0, C)``, naming the env index and the variable.
        """
        arr = np.asarray(obs)
        if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"obs must be a numeric array, got dtype {arr.dtype}")
        shape = (self.num_envs, len(self._variables))
        if arr.shape != shape:
            raise ValueError(f"obs must have shape {shape}, got {arr.shape}")
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        finite = np.isfinite(arr)
        if not finite.all():
            i, j = np.argwhere(~finite)[0]
            raise ValueError(
                f"env {i}: obs[{i}, {j}] ({self._variables[int(j)].name}) is not finite: "
                f"{arr[i, j]}"
            )
        if self._cat_index.size:
            vals = arr[:, self._cat_index].astype(np.float64)
            bad = (vals != np.round(vals)) | (vals < 0) | (vals >= self._cat_classes)
            if bad.any():
                i, k = np.argwhere(bad)[0]
                j = int(self._cat_index[k])
                var = self._variables[j]
                raise ValueError(
                    f"env {i}: obs[{i}, {j}] ({var.name}) must be a class index in "
                    f"[0, {var.num_classes}), got {arr[i, j]}"
                )
        self._core.set_state(arr)

    def render(self) -> tuple[npt.NDArray[np.uint8], ...] | None:
        """With ``render_mode="rgb_array"``: one uint8 ``[H, W, 3]`` picture per env
        (:meth:`frame`); otherwise ``None``."""
        if self.render_mode != "rgb_array":
            return None
        return tuple(self.frame(i) for i in range(self.num_envs))

    def frame(self, index: int) -> npt.NDArray[np.uint8]:
        """A uint8 ``[H, W, 3]`` picture of env ``index``'s current state (environments with an
        ``"rgb_array"`` render mode implement it)."""
        raise TypeError(f"{type(self).__name__} has no rgb_array render mode: it draws no pictures")

    def _env_index(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index must be an int, got {type(index).__name__}")
        if not 0 <= index < self.num_envs:
            raise ValueError(f"index must be in [0, {self.num_envs}), got {index}")
        return int(index)

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release: the Rust core is freed with the Python object."""

    # --- hooks and helpers ------------------------------------------------------------------

    def _apply_reset_options(self, options: dict[str, Any]) -> None:
        """Consume (pop) subclass-specific keys of ``reset(options=...)``; leftovers are errors."""

    def _seeds(self, seed: int | Sequence[int] | None) -> npt.NDArray[np.uint64] | None:
        if seed is None:
            return None
        if isinstance(seed, (int, np.integer)):
            if not 0 <= seed <= 2**64 - self.num_envs:
                raise ValueError(f"seed must be in [0, 2**64 - num_envs], got {seed}")
            return np.arange(int(seed), int(seed) + self.num_envs, dtype=np.uint64)
        values = list(seed) if isinstance(seed, (Sequence, np.ndarray)) else None
        if values is None or len(values) != self.num_envs:
            raise ValueError(
                f"seed must be an int or {self.num_envs} ints (one per env), got {seed!r}"
            )
        for i, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"seed of env {i} must be an int, got {v!r}")
            if not 0 <= v < 2**64:
                raise ValueError(f"seed of env {i} must be in [0, 2**64), got {v}")
        return np.array([int(v) for v in values], dtype=np.uint64)

    def _convert_actions(self, actions: npt.ArrayLike) -> npt.NDArray[Any]:
        arr = np.asarray(actions)
        if self._discrete:
            if not np.issubdtype(arr.dtype, np.integer):
                raise TypeError(f"actions must be an integer array, got dtype {arr.dtype}")
        elif not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise TypeError(f"actions must be a float array, got dtype {arr.dtype}")
        if arr.shape != self._action_shape:
            raise ValueError(f"actions must have shape {self._action_shape}, got {arr.shape}")
        if self._discrete:
            if arr.dtype.kind == "u" and arr.size and arr.max() > np.iinfo(np.int64).max:
                i = int(np.argmax(arr))
                raise ValueError(f"action {arr.flat[i]} of env {i} is out of range")
            return np.ascontiguousarray(arr, dtype=np.int64)
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        finite = np.isfinite(arr).all(axis=1)
        if not finite.all():
            i = int(np.argmin(finite))
            raise ValueError(f"env {i}: actions are not finite: {arr[i]}")
        return arr


def _single_info(info: dict[str, Any]) -> dict[str, Any]:
    """Env 0's entries of a vector env's info (gymnasium's ``_key`` masks dropped)."""
    return {
        k: v[0].item() if hasattr(v[0], "item") else v[0]
        for k, v in info.items()
        if not k.startswith("_")
    }


class SingleEnv(gymnasium.Env):
    """A single gymnasium ``Env`` over a ``num_envs=1`` :class:`RustVectorEnv`.

    Used by ``gymnasium.make``; passes ``check_env``. Observations are float32 ``[d]``. The
    vector env is available as ``vector_env``; ``variables``, ``ground_truth_graph`` and
    ``set_state`` (on a ``[d]`` state) are forwarded.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, vector_env: RustVectorEnv, render_mode: str | None = None) -> None:
        if vector_env.num_envs != 1:
            raise ValueError(
                f"SingleEnv needs a vector env with num_envs=1, got {vector_env.num_envs}"
            )
        modes = vector_env.metadata.get("render_modes", [])
        if render_mode is not None and render_mode not in modes:
            raise ValueError(f"render_mode must be None or one of {modes}, got {render_mode!r}")
        self.metadata = {**self.metadata, "render_modes": list(modes)}
        if "render_fps" in vector_env.metadata:
            self.metadata["render_fps"] = vector_env.metadata["render_fps"]
        self.render_mode = render_mode
        vector_env.render_mode = render_mode
        self.vector_env = vector_env
        self.observation_space = vector_env.single_observation_space
        self.action_space = vector_env.single_action_space
        self._discrete = vector_env.variables.action.is_discrete

    @property
    def variables(self) -> VariableSpec:
        return self.vector_env.variables

    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        return self.vector_env.ground_truth_graph()

    def set_state(self, obs: npt.ArrayLike) -> None:
        self.vector_env.set_state(np.asarray(obs)[None])

    def render(self) -> npt.NDArray[np.uint8] | None:
        """With ``render_mode="rgb_array"``, a uint8 ``[H, W, 3]`` picture of the state."""
        return self.vector_env.frame(0) if self.render_mode == "rgb_array" else None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        obs, info = self.vector_env.reset(seed=seed, options=options)
        return obs[0].copy(), _single_info(info)

    def step(
        self, action: Any
    ) -> tuple[npt.NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if self._discrete:
            a = np.asarray(action)
            if a.shape != () or not np.issubdtype(a.dtype, np.integer):
                raise TypeError(f"action must be an int, got {action!r}")
            actions: npt.NDArray[Any] = a.astype(np.int64).reshape(1)
        else:
            actions = np.asarray(action, dtype=np.float32)[None]
        obs, reward, terminated, truncated, info = self.vector_env.step(actions)
        return (
            obs[0].copy(),
            float(reward[0]),
            bool(terminated[0]),
            bool(truncated[0]),
            _single_info(info),
        )


def make_single_env(vector_cls: Callable[..., RustVectorEnv], **kwargs: Any) -> SingleEnv:
    """``gymnasium.make`` entry point: one env of ``vector_cls`` as a gymnasium ``Env`` (keyword
    arguments as for ``vector_cls``, without ``num_envs``; ``render_mode``: None or
    ``"rgb_array"``)."""
    render_mode = kwargs.pop("render_mode", None)
    if "num_envs" in kwargs:
        raise TypeError("gymnasium.make builds one env; use gymnasium.make_vec for num_envs")
    return SingleEnv(vector_cls(num_envs=1, **kwargs), render_mode=render_mode)
