"""Transition datasets: in-memory arrays, the on-disk chunk format, episode splits, sampling.

On disk a dataset is a directory::

    DIR/spec.json         {"variables": VariableSpec.to_dict(), "env": NAME, "env_kwargs": {},
                           "complete": true, "chunks": [{"file": "chunk-000000.npz",
                           "rows": n}, ...], "run": {...}}
    DIR/chunk-000000.npz  obs float32 [n, d]; action int64 [n] (discrete) or float32 [n, n_a];
                          next_obs float32 [n, d]; episode int64 [n]

``episode`` is a globally unique episode id; the rows of one episode are consecutive and in time
order, and ``next_obs`` is always the true successor of ``obs``. Chunks are written to a temporary
name and ``os.replace``-d into place, so a crash loses at most the chunk being written.

``spec.json`` is written with ``"complete": false`` when a collection starts and rewritten with
the list of chunks and their row counts when it ends; :meth:`TransitionDataset.load` refuses an
incomplete collection, a listed chunk that is missing or has other rows, a chunk file that is
not listed (no mixing of two collections), unreadable files and non-finite observations, each
with a one-line ``ValueError`` naming the file. (A ``spec.json`` without ``"complete"``, as other
writers produce, lists no chunks: every ``chunk-*.npz`` is read.) ``"run"`` is optional metadata
of the writer (:mod:`cdl.train` stores the identity of the run that collected the data).

Training samples ``H``-step segments ``s_t, a_t, ..., a_{t+H-1}, s_{t+H}`` from single episodes
(:class:`SegmentSampler`): the valid start rows are computed once, and a batch is one fancy-index
into the arrays, with no Python work per sample.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cdl._io import atomic_json, atomic_savez
from cdl.spec import VariableSpec

__all__ = ["SegmentSampler", "TransitionDataset", "read_spec", "write_chunk", "write_spec"]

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
    *,
    chunks: Sequence[tuple[str, int]] | None = None,
    run: Mapping[str, Any] | None = None,
) -> None:
    """Write ``spec.json`` atomically: ``"complete": false`` without ``chunks``; with the
    ``(file name, rows)`` of every chunk, the finished dataset's manifest. ``run``: metadata of
    the writer, stored as ``"run"``."""
    meta: dict[str, Any] = {"variables": spec.to_dict(), "env": env, "env_kwargs": dict(env_kwargs)}
    meta["complete"] = chunks is not None
    if chunks is not None:
        meta["chunks"] = [{"file": name, "rows": int(rows)} for name, rows in chunks]
    if run is not None:
        meta["run"] = dict(run)
    atomic_json(Path(directory) / "spec.json", meta)


def read_spec(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``spec.json`` of a dataset directory as a dict; ``ValueError`` naming the file when
    it is missing, unreadable or not a dataset description."""
    path = Path(directory) / "spec.json"
    if not path.exists():
        raise ValueError(f"{Path(directory)} is not a transition dataset: {path} does not exist")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not readable as a dataset description (JSON: {exc})") from exc
    if not isinstance(meta, dict) or "variables" not in meta:
        raise ValueError(f"{path}: not a dataset description (no 'variables')")
    return meta


def _read_chunk(chunk: Path) -> dict[str, npt.NDArray[Any]]:
    keys = ("obs", "action", "next_obs", "episode")
    try:
        with np.load(chunk, allow_pickle=False) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise ValueError(f"{chunk} has no array(s) {missing}")
            arrays = {k: data[k] for k in keys}
    except ValueError as exc:
        if str(exc).startswith(str(chunk)):
            raise
        raise ValueError(f"{chunk}: not a readable dataset chunk ({exc})") from exc
    except Exception as exc:  # BadZipFile (bad CRC, truncation), EOFError, OSError, ...
        raise ValueError(f"{chunk}: not a readable dataset chunk ({exc})") from exc
    rows = {k: len(v) if v.ndim else -1 for k, v in arrays.items()}
    if len(set(rows.values())) != 1:
        raise ValueError(f"{chunk}: arrays of different lengths {rows}")
    for key in ("obs", "next_obs"):
        if not np.issubdtype(arrays[key].dtype, np.number):
            raise ValueError(f"{chunk}: {key} is not numeric (dtype {arrays[key].dtype})")
        if not np.isfinite(arrays[key]).all():
            raise ValueError(f"{chunk}: {key} holds NaN or infinite values")
    return arrays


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
        """Write ``spec.json`` and ``chunk-*.npz`` files of at most ``chunk_size`` rows
        (``spec.json`` first as incomplete, then with the chunk manifest)."""
        path = Path(directory)
        path.mkdir(parents=True, exist_ok=True)
        write_spec(path, self.spec, self.env, self.env_kwargs)
        written: list[tuple[str, int]] = []
        for index, start in enumerate(range(0, max(1, len(self)), chunk_size)):
            rows = slice(start, start + chunk_size)
            chunk = write_chunk(
                path,
                index,
                obs=self.obs[rows],
                action=self.action[rows],
                next_obs=self.next_obs[rows],
                episode=self.episode[rows],
            )
            written.append((chunk.name, len(self.episode[rows])))
        write_spec(path, self.spec, self.env, self.env_kwargs, chunks=written)

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> TransitionDataset:
        """Read a dataset directory (all ``chunk-*.npz`` in order)."""
        path = Path(directory)
        spec_path = path / "spec.json"
        meta = read_spec(path)
        try:
            spec = VariableSpec.from_dict(meta["variables"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{spec_path}: invalid variables ({exc})") from exc
        if meta.get("complete") is False:
            raise ValueError(
                f"{path} is an incomplete collection ({spec_path} says complete: false): "
                "collect it again"
            )
        found = sorted(path.glob("chunk-*.npz"))
        manifest = meta.get("chunks")
        if manifest is not None:
            try:
                listed = [(str(c["file"]), int(c["rows"])) for c in manifest]
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{spec_path}: invalid chunk list ({exc})") from exc
            names = {name for name, _ in listed}
            missing = [name for name in sorted(names) if not (path / name).is_file()]
            if missing:
                raise ValueError(f"{path} misses chunk(s) {missing} listed in {spec_path}")
            extra = [p.name for p in found if p.name not in names]
            if extra:
                raise ValueError(
                    f"{path} holds chunk(s) {extra} that {spec_path} does not list: files of "
                    "another collection; refusing to mix them in"
                )
        else:
            listed = [(p.name, -1) for p in found]
        if not listed:
            raise ValueError(f"{path} has no chunk-*.npz files")
        parts: dict[str, list[npt.NDArray[Any]]] = {
            k: [] for k in ("obs", "action", "next_obs", "episode")
        }
        for name, rows in listed:
            arrays = _read_chunk(path / name)
            if rows >= 0 and len(arrays["episode"]) != rows:
                raise ValueError(
                    f"{path / name} has {len(arrays['episode'])} rows, {spec_path} lists {rows}"
                )
            for key, values in parts.items():
                values.append(arrays[key])
        try:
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
        except ValueError as exc:
            reason = f"chunks do not form a dataset of {spec_path} ({exc})"
            raise ValueError(f"{path}: {reason}") from exc


class SeededStream:
    """A sampler's numpy ``Generator`` (:attr:`rng`) whose state checkpoints hold."""

    rng: np.random.Generator

    @property
    def state(self) -> dict[str, Any]:
        """The random stream's state (JSON-ready); assign it back to continue the stream."""
        return dict(self.rng.bit_generator.state)

    @state.setter
    def state(self, value: dict[str, Any]) -> None:
        self.rng.bit_generator.state = value


class SegmentSampler(SeededStream):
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
