"""Transition collection from the batched environments.

:func:`collect` steps a batched env (``num_envs`` copies at once, gymnasium NEXT_STEP autoreset)
with a collection policy and records ``(obs, action, next_obs, episode)`` rows. The step that
follows the end of an episode only resets the env (its action is ignored), so it is not recorded:
``next_obs`` is always a true successor. Episode ids are unique and increase in the order
episodes start; rows are grouped by episode, in time order. With ``out_dir`` the rows of finished
episodes are written as atomic chunks while collecting.

Policies: ``"random"``, uniform random actions; any other name is asked of the env as
``policy_actions(name)`` (physical: ``"scripted"``, the env's scripted interaction policy);
or any callable ``policy(obs, rng) -> actions``. A family's default policy, the paper's, is
:attr:`cdl.envs.EnvFamily.default_policy`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cdl._io import DirLock
from cdl.data.dataset import CHUNK_PATTERN, TransitionDataset, write_chunk, write_spec
from cdl.spec import VariableSpec

__all__ = ["collect", "make_env"]

Policy = Callable[[npt.NDArray[np.float32], np.random.Generator], npt.NDArray[Any]]


def make_env(name: str, num_envs: int = 1, seed: int = 0, **kwargs: Any) -> Any:
    """The batched environment of the registered family ``name`` (:func:`cdl.envs.get_family`:
    ``"chemical"``, ``"physical"``, ``"manipulation"`` or one a user registered)."""
    from cdl.envs import get_family

    return get_family(name).make(num_envs, seed, **kwargs)


def _policy_fn(env: Any, policy: str | Policy) -> Policy:
    if callable(policy):
        return policy
    spec: VariableSpec = env.variables
    b = env.num_envs
    if policy == "random":
        return lambda obs, rng: spec.action.sample(rng, b)
    if hasattr(env, "policy_actions"):
        return lambda obs, rng: np.asarray(env.policy_actions(policy))
    raise ValueError(f"policy must be 'random', a callable, or a policy of the env; got {policy!r}")


def collect(
    env: Any,
    num_transitions: int,
    policy: str | Policy = "random",
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    chunk_size: int = 100_000,
    env_name: str = "",
    env_kwargs: Mapping[str, Any] | None = None,
    run: Mapping[str, Any] | None = None,
) -> TransitionDataset:
    """Collect ``num_transitions`` transitions from the batched ``env``.

    ``seed`` seeds the env reset and the random policy. With ``out_dir`` the dataset is also
    written there: ``spec.json`` first (marked incomplete; chunk files of an earlier collection
    there are removed), then chunks of at most ``chunk_size`` rows, then ``spec.json`` with the
    chunk manifest. The directory is locked (:class:`cdl._io.DirLock`) while collecting, so a
    second collection into it fails with an error naming the holder's PID. ``run`` is stored in
    ``spec.json`` as the writer's metadata.
    """
    for name, value in (("num_transitions", num_transitions), ("chunk_size", chunk_size)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if num_transitions < 1:
        raise ValueError(f"num_transitions must be >= 1, got {num_transitions}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if out_dir is None:
        return _collect(env, num_transitions, policy, seed, None, chunk_size, env_name, env_kwargs)
    with DirLock(out_dir, "dataset"):
        return _collect(
            env, num_transitions, policy, seed, Path(out_dir), chunk_size, env_name, env_kwargs, run
        )


def _collect(
    env: Any,
    num_transitions: int,
    policy: str | Policy,
    seed: int,
    out: Path | None,
    chunk_size: int,
    env_name: str,
    env_kwargs: Mapping[str, Any] | None,
    run: Mapping[str, Any] | None = None,
) -> TransitionDataset:
    spec: VariableSpec = env.variables
    act_fn = _policy_fn(env, policy)
    rng = np.random.default_rng(seed)
    b = env.num_envs
    if out is not None:
        write_spec(out, spec, env_name, env_kwargs or {}, run=run)
        for stale in out.glob("chunk-*.npz"):
            stale.unlink()

    columns: dict[str, list[npt.NDArray[Any]]] = {
        k: [] for k in ("obs", "action", "next_obs", "episode")
    }
    pending = 0  # recorded rows not yet written
    chunks: list[dict[str, npt.NDArray[Any]]] = []
    episode = np.arange(b, dtype=np.int64)
    next_episode = b
    reset_now = np.zeros(b, dtype=bool)  # this step only resets the env
    total = 0
    obs, _ = env.reset(seed=seed)
    obs = np.array(obs, dtype=np.float32)

    def take(rows: int | None) -> dict[str, npt.NDArray[Any]]:
        """Rows of finished episodes (all rows when ``rows`` is None), grouped by episode."""
        nonlocal columns
        merged = {k: np.concatenate(v) for k, v in columns.items()}
        order = np.argsort(merged["episode"], kind="stable")
        merged = {k: v[order] for k, v in merged.items()}
        if rows is None:
            columns = {k: [] for k in columns}
            return merged
        done = merged["episode"] < episode.min()
        cut = int(np.count_nonzero(done))
        columns = {k: [v[cut:]] for k, v in merged.items()}
        return {k: v[:cut] for k, v in merged.items()}

    while total < num_transitions:
        actions = act_fn(obs, rng)
        next_obs, _, terminated, truncated, _ = env.step(actions)
        next_obs = np.array(next_obs, dtype=np.float32)
        keep = np.flatnonzero(~reset_now)[: num_transitions - total]
        columns["obs"].append(obs[keep])
        columns["action"].append(np.asarray(actions)[keep])
        columns["next_obs"].append(next_obs[keep])
        columns["episode"].append(episode[keep])
        total += len(keep)
        pending += len(keep)
        started = np.flatnonzero(reset_now)
        episode[started] = next_episode + np.arange(len(started))
        next_episode += len(started)
        reset_now = np.asarray(terminated) | np.asarray(truncated)
        obs = next_obs
        if out is not None and pending >= chunk_size:
            ready = take(chunk_size)
            while len(ready["episode"]) >= chunk_size:
                part = {k: v[:chunk_size] for k, v in ready.items()}
                write_chunk(out, len(chunks), **part)
                chunks.append(part)
                ready = {k: v[chunk_size:] for k, v in ready.items()}
            # Put back the rows of the finished episodes that did not fill a chunk.
            columns = {k: [ready[k], *columns[k]] for k in columns}
            pending = sum(len(v) for v in columns["episode"])
    rest = take(None)
    for start in range(0, len(rest["episode"]), chunk_size):
        part = {k: v[start : start + chunk_size] for k, v in rest.items()}
        if out is not None:
            write_chunk(out, len(chunks), **part)
        chunks.append(part)
    if out is not None:
        manifest = [(CHUNK_PATTERN.format(i), len(c["episode"])) for i, c in enumerate(chunks)]
        write_spec(out, spec, env_name, env_kwargs or {}, chunks=manifest, run=run)
    data = {k: np.concatenate([c[k] for c in chunks]) for k in columns}
    return TransitionDataset(spec, **data, env=env_name, env_kwargs=dict(env_kwargs or {}))
