"""Transition datasets: in-memory arrays, the on-disk chunk format, episode splits, sampling.

On disk a dataset is a directory::

    DIR/spec.json         {"variables": VariableSpec.to_dict(), "env": NAME, "env_kwargs": {}}
    DIR/chunk-000000.npz  obs float32 [n, d]; action int64 [n] (discrete) or float32 [n, n_a];
                          next_obs float32 [n, d]; episode int64 [n]

``episode`` is a globally unique episode id; the rows of one episode are consecutive and in time
order, and ``next_obs`` is always the true successor of ``obs``. Chunks are written to a temporary
name and ``os.replace``-d into place, so a crash loses at most the chunk being written.

Training samples ``H``-step segments ``s_t, a_t, ..., a_{t+H-1}, s_{t+H}`` from single episodes
(:class:`SegmentSampler`): the valid start rows are computed once, and a batch is one fancy-index
into the arrays, with no Python work per sample.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cdl._io import atomic_json, atomic_savez
from cdl.spec import VariableSpec

__all__ = ["SegmentSampler", "TransitionDataset", "write_chunk"]

CHUNK_PATTERN = "chunk-{:06d}.npz"


def write_chunk(directory: str | os.PathLike[str], index: int, **arrays: npt.NDArray[Any]) -> Path:
    """Write ``chunk-<index>.npz`` atomically (temporary name, then ``os.replace``)."""
    path = Path(directory) / CHUNK_PATTERN.format(index)
    return atomic_savez(path, **arrays)


def write_spec(
    directory: str | os.PathLike[str],
    spec: VariableSpec,
    env: str,
    env_kwargs: Mapping[str, Any],
) -> None:
    """Write ``spec.json`` atomically."""
    atomic_json(
        Path(directory) / "spec.json",
        {"variables": spec.to_dict(), "env": env, "env_kwargs": dict(env_kwargs)},
    )


@dataclass
class TransitionDataset:
    """One-step transitions ``(obs, action, next_obs)`` with their episode ids."""

    spec: VariableSpec
    obs: npt.NDArray[np.float32]
    action: npt.NDArray[Any]
    next_obs: npt.NDArray[np.float32]
    episode: npt.NDArray[np.int64]
    env: str = ""
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        d = len(self.spec)
        n = len(self.obs)
        self.obs = np.ascontiguousarray(self.obs, dtype=np.float32)
        self.next_obs = np.ascontiguousarray(self.next_obs, dtype=np.float32)
        self.episode = np.ascontiguousarray(self.episode, dtype=np.int64)
        for name, array in (("obs", self.obs), ("next_obs", self.next_obs)):
            if array.shape != (n, d):
                raise ValueError(f"{name} must have shape [n, {d}], got {array.shape}")
        if self.spec.action.is_discrete:
            self.action = np.ascontiguousarray(self.action, dtype=np.int64)
            want: tuple[int, ...] = (n,)
        else:
            self.action = np.ascontiguousarray(self.action, dtype=np.float32)
            want = (n, self.spec.action.n)
        if self.action.shape != want:
            raise ValueError(f"action must have shape {list(want)}, got {self.action.shape}")
        if self.episode.shape != (n,):
            raise ValueError(f"episode must have shape [{n}], got {self.episode.shape}")
        if n and np.any(np.diff(self.episode) != 0):
            starts = np.flatnonzero(np.diff(self.episode)) + 1
            ids = self.episode[np.r_[0, starts]]
            if len(np.unique(ids)) != len(ids):
                raise ValueError("the rows of each episode must be consecutive")

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def num_episodes(self) -> int:
        return len(np.unique(self.episode))

    def subset(self, rows: npt.NDArray[np.int64]) -> TransitionDataset:
        """The dataset restricted to ``rows`` (in the given order)."""
        return TransitionDataset(
            self.spec,
            self.obs[rows],
            self.action[rows],
            self.next_obs[rows],
            self.episode[rows],
            self.env,
            dict(self.env_kwargs),
        )

    def split(
        self, heldout_fraction: float = 0.1, seed: int = 0
    ) -> tuple[TransitionDataset, TransitionDataset]:
        """``(train, heldout)``: a random ``heldout_fraction`` of the *episodes* is held out.

        At least one episode lands on each side when there are two or more.
        """
        if not 0.0 < heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {heldout_fraction}")
        ids = np.unique(self.episode)
        if len(ids) < 2:
            raise ValueError(f"need at least 2 episodes to split, got {len(ids)}")
        rng = np.random.default_rng(seed)
        count = min(len(ids) - 1, max(1, round(heldout_fraction * len(ids))))
        held = np.isin(self.episode, rng.choice(ids, size=count, replace=False))
        return self.subset(np.flatnonzero(~held)), self.subset(np.flatnonzero(held))

    # ------------------------------------------------------------------ disk format
    def save(self, directory: str | os.PathLike[str], chunk_size: int = 100_000) -> None:
        """Write ``spec.json`` and ``chunk-*.npz`` files of at most ``chunk_size`` rows."""
        path = Path(directory)
        path.mkdir(parents=True, exist_ok=True)
        write_spec(path, self.spec, self.env, self.env_kwargs)
        for index, start in enumerate(range(0, max(1, len(self)), chunk_size)):
            rows = slice(start, start + chunk_size)
            write_chunk(
                path,
                index,
                obs=self.obs[rows],
                action=self.action[rows],
                next_obs=self.next_obs[rows],
                episode=self.episode[rows],
            )

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> TransitionDataset:
        """Read a dataset directory (all ``chunk-*.npz`` in order)."""
        path = Path(directory)
        spec_path = path / "spec.json"
        if not spec_path.exists():
            raise ValueError(f"{path} is not a transition dataset: {spec_path} does not exist")
        meta = json.loads(spec_path.read_text())
        spec = VariableSpec.from_dict(meta["variables"])
        chunks = sorted(path.glob("chunk-*.npz"))
        if not chunks:
            raise ValueError(f"{path} has no chunk-*.npz files")
        parts: dict[str, list[npt.NDArray[Any]]] = {
            k: [] for k in ("obs", "action", "next_obs", "episode")
        }
        for chunk in chunks:
            with np.load(chunk) as data:
                for key, values in parts.items():
                    if key not in data:
                        raise ValueError(f"{chunk} has no array {key!r}")
                    values.append(data[key])
        obs, action, next_obs, episode = (
            np.concatenate(parts[k]) for k in ("obs", "action", "next_obs", "episode")
        )
        return cls(
            spec,
            obs,
            action,
            next_obs,
            episode,
            env=meta.get("env", ""),
            env_kwargs=meta.get("env_kwargs", {}),
        )


class SegmentSampler:
    """Random ``H``-step segments of single episodes, as torch tensors.

    ``sample(B)`` returns ``obs [B, H + 1, d]`` (float32) and ``actions [B, H]`` (int64) or
    ``[B, H, n]`` (float32). Row ``t`` starts a valid segment when rows ``t .. t + H - 1`` belong
    to one episode (they are then consecutive steps). The random stream is a numpy ``Generator``
    whose state is part of training checkpoints (:attr:`state`).
    """

    def __init__(self, dataset: TransitionDataset, horizon: int, seed: int = 0) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.dataset = dataset
        self.horizon = horizon
        ep = dataset.episode
        n = len(ep) - horizon + 1
        self.starts = np.flatnonzero(ep[:n] == ep[horizon - 1 :]) if n > 0 else np.zeros(0, int)
        if len(self.starts) == 0:
            raise ValueError(
                f"no episode of the dataset ({len(dataset)} rows) has {horizon} consecutive steps"
            )
        self.rng = np.random.default_rng(seed)
        self._obs = torch.from_numpy(dataset.obs)
        self._next = torch.from_numpy(dataset.next_obs)
        self._action = torch.from_numpy(dataset.action)

    @property
    def state(self) -> dict[str, Any]:
        """The random stream's state (JSON-ready); assign it back to continue the stream."""
        return dict(self.rng.bit_generator.state)

    @state.setter
    def state(self, value: dict[str, Any]) -> None:
        self.rng.bit_generator.state = value

    def sample(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        # Gathered with numpy (a third of the time of torch's indexing at training sizes).
        starts = self.starts[self.rng.integers(0, len(self.starts), size=batch_size)]
        rows = starts[:, None] + np.arange(self.horizon)  # [B, H]
        data = self.dataset
        obs = np.concatenate([data.obs[rows], data.next_obs[rows[:, -1:]]], axis=1)
        return torch.from_numpy(obs), torch.from_numpy(data.action[rows])

    def sample_transitions(
        self, batch_size: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(obs [B, d], action, next_obs [B, d])``: one-step transitions, uniform over rows."""
        rows = torch.from_numpy(self.rng.integers(0, len(self.dataset), size=batch_size))
        return self._obs[rows], self._action[rows], self._next[rows]
