"""Memory-mapped transition datasets: train on more transitions than fit in memory.

A packed dataset is a directory of plain ``.npy`` files, opened with ``numpy.load(...,
mmap_mode="r")`` so that only the pages a batch touches are read::

    DIR/spec.json       {"format": "cdl-mapped-1", "variables": ..., "env": ..., "env_kwargs":
                         ..., "rows": N, "states": S, "complete": true}
    DIR/states.npy      float32 [S, d]: each episode's states s_0 .. s_T, one after another
    DIR/obs_index.npy   int64 [N]: the row in states.npy of transition r's state; its successor
                        is the next row (so no next_obs is stored: S = N + the number of
                        episodes, about half the bytes of obs and next_obs)
    DIR/action.npy      int64 [N] (discrete) or float32 [N, n]
    DIR/episode.npy     int64 [N]

Plain ``.npy`` memory maps were chosen over Arrow and zarr because numpy reads them with no
further dependency, a batch is one fancy index into the map (no chunk decompression), and the
operating system's page cache does the caching. :func:`pack` writes the directory from a
transition dataset (a directory of ``chunk-*.npz`` files, read one chunk at a time, or a
:class:`~cdl.data.TransitionDataset`); :class:`MappedTransitions` opens it, and ``cdl train
--data DIR`` trains on it with :class:`MappedSegmentSampler`, which never loads the whole
dataset: the train / held-out split is by episode as for in-memory data (the held-out
episodes, a small fraction, are read into memory), and the models' input standardisation is
fitted on at most :data:`NORMALIZATION_ROWS` training transitions drawn with the run's seed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cdl._io import atomic_json
from cdl.data.dataset import SeededStream, TransitionDataset, _read_chunk, read_spec
from cdl.spec import VariableSpec

__all__ = [
    "FORMAT",
    "NORMALIZATION_ROWS",
    "MappedSegmentSampler",
    "MappedTransitions",
    "is_mapped",
    "pack",
]

FORMAT = "cdl-mapped-1"
NORMALIZATION_ROWS = 1_000_000
"""Training transitions the input standardisation of a model is fitted on (all of them when
there are fewer)."""


def is_mapped(directory: str | os.PathLike[str]) -> bool:
    """Whether ``directory`` holds a packed (memory-mapped) dataset."""
    path = Path(directory) / "spec.json"
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _chunks(source: Path) -> list[Path]:
    meta = read_spec(source)
    if meta.get("complete") is False:
        raise ValueError(f"{source} is an incomplete collection: collect it again")
    listed = meta.get("chunks")
    if listed is not None:
        return [source / str(c["file"]) for c in listed]
    found = sorted(source.glob("chunk-*.npz"))
    if not found:
        raise ValueError(f"{source} has no chunk-*.npz files")
    return found


def pack(
    source: str | os.PathLike[str] | TransitionDataset, out: str | os.PathLike[str]
) -> MappedTransitions:
    """Write the packed form of ``source`` (a dataset directory, read one chunk at a time, or a
    :class:`TransitionDataset`) into ``out`` and open it. Rows keep their order; a new episode
    segment starts wherever the episode id changes or ``next_obs`` is not the next row's
    ``obs``."""
    target = Path(out)
    if target.exists() and any(target.iterdir()):
        raise ValueError(f"out={str(out)!r} exists and is not empty")
    if isinstance(source, TransitionDataset):
        parts: list[Any] = [source]
        spec, env, env_kwargs = source.spec, source.env, source.env_kwargs
    else:
        where = Path(source)
        meta = read_spec(where)
        spec = VariableSpec.from_dict(meta["variables"])
        env, env_kwargs = str(meta.get("env", "")), dict(meta.get("env_kwargs", {}))
        parts = _chunks(where)

    def load(part: Any) -> dict[str, npt.NDArray[Any]]:
        if isinstance(part, TransitionDataset):
            return {k: getattr(part, k) for k in ("obs", "action", "next_obs", "episode")}
        return _read_chunk(part)

    # Pass 1: rows and segments (states = rows + one final successor per segment).
    rows = states = 0
    last: tuple[int, npt.NDArray[np.float32]] | None = None
    for part in parts:
        arrays = load(part)
        if len(arrays["episode"]) == 0:
            continue
        rows += len(arrays["episode"])
        states += len(arrays["episode"]) + int(_segment_starts(arrays, last).sum())
        last = (int(arrays["episode"][-1]), arrays["next_obs"][-1])
    if rows == 0:
        raise ValueError("the dataset has no transitions")
    target.mkdir(parents=True, exist_ok=True)
    action_shape: tuple[int, ...] = (rows,) if spec.action.is_discrete else (rows, spec.action.n)
    action_dtype = np.int64 if spec.action.is_discrete else np.float32
    files = {
        "states": np.lib.format.open_memmap(
            target / "states.npy", "w+", np.float32, (states, len(spec))
        ),
        "obs_index": np.lib.format.open_memmap(target / "obs_index.npy", "w+", np.int64, (rows,)),
        "action": np.lib.format.open_memmap(
            target / "action.npy", "w+", action_dtype, action_shape
        ),
        "episode": np.lib.format.open_memmap(target / "episode.npy", "w+", np.int64, (rows,)),
    }
    # Pass 2: states (each row's obs, and next_obs where a segment ends), index, actions.
    row = state = 0
    last = None
    for part in parts:
        arrays = load(part)
        n = len(arrays["episode"])
        if n == 0:
            continue
        starts_new = _segment_starts(arrays, last)
        # State index of each row: one extra state before every row that starts a new segment
        # after the first (the previous segment's final successor).
        shift = np.cumsum(starts_new) - (1 if last is None else 0)
        index = state + np.arange(n) + shift
        if last is not None and starts_new[0]:
            files["states"][index[0] - 1] = last[1]
        files["states"][index] = arrays["obs"]
        ends = np.flatnonzero(np.r_[starts_new[1:], False])
        files["states"][index[ends] + 1] = arrays["next_obs"][ends]
        files["obs_index"][row : row + n] = index
        files["action"][row : row + n] = arrays["action"]
        files["episode"][row : row + n] = arrays["episode"]
        row += n
        state = int(index[-1]) + 1
        last = (int(arrays["episode"][-1]), arrays["next_obs"][-1])
    assert last is not None
    files["states"][state] = last[1]
    assert state + 1 == states, (state, states)
    for array in files.values():
        array.flush()
    del files
    atomic_json(
        target / "spec.json",
        {
            "format": FORMAT,
            "variables": spec.to_dict(),
            "env": env,
            "env_kwargs": env_kwargs,
            "rows": rows,
            "states": states,
            "complete": True,
        },
    )
    return MappedTransitions(target)


def _segment_starts(
    arrays: dict[str, npt.NDArray[Any]], last: tuple[int, npt.NDArray[np.float32]] | None
) -> npt.NDArray[np.bool_]:
    """``[n]``: whether row ``t`` starts a new segment (another episode, or a state that is not
    the previous row's successor)."""
    ep, obs, nxt = arrays["episode"], arrays["obs"], arrays["next_obs"]
    starts = np.ones(len(ep), dtype=bool)
    if len(ep) > 1:
        starts[1:] = (ep[1:] != ep[:-1]) | np.any(obs[1:] != nxt[:-1], axis=1)
    if last is not None and len(ep):
        starts[0] = ep[0] != last[0] or bool(np.any(obs[0] != last[1]))
    return starts


class MappedTransitions:
    """A packed dataset (module docstring), memory-mapped: ``len``, ``spec``, the episode ids
    and actions as read-only maps, and ``obs(rows)`` / ``next_obs(rows)`` gathers."""

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.path = Path(directory)
        spec_path = self.path / "spec.json"
        meta = read_spec(self.path)
        if meta.get("format") != FORMAT or meta.get("complete") is not True:
            raise ValueError(f"{spec_path}: not a complete packed dataset ({FORMAT})")
        self.spec = VariableSpec.from_dict(meta["variables"])
        self.env = str(meta.get("env", ""))
        self.env_kwargs = dict(meta.get("env_kwargs", {}))
        maps: dict[str, npt.NDArray[Any]] = {}
        for name in ("states", "obs_index", "action", "episode"):
            try:
                maps[name] = np.load(self.path / f"{name}.npy", mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise ValueError(f"{self.path / name}.npy: not readable ({exc})") from exc
        self.states, self.obs_index = maps["states"], maps["obs_index"]
        self.action, self.episode = maps["action"], maps["episode"]
        n, d = int(meta["rows"]), len(self.spec)
        if self.states.shape != (int(meta["states"]), d) or self.obs_index.shape != (n,):
            raise ValueError(
                f"{self.path}: arrays do not match {spec_path} (states {self.states.shape}, "
                f"obs_index {self.obs_index.shape}, {n} rows of {d} variables)"
            )
        if len(self.action) != n or self.episode.shape != (n,):
            raise ValueError(f"{self.path}: action / episode do not have {n} rows")

    def __len__(self) -> int:
        return len(self.episode)

    def obs(self, rows: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        return np.asarray(self.states[self.obs_index[rows]])

    def next_obs(self, rows: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        return np.asarray(self.states[self.obs_index[rows] + 1])

    def rows_of(self, rows: npt.NDArray[np.int64]) -> TransitionDataset:
        """The transitions ``rows`` as an in-memory :class:`TransitionDataset`."""
        return TransitionDataset(
            self.spec,
            self.obs(rows),
            np.asarray(self.action[rows]),
            self.next_obs(rows),
            np.asarray(self.episode[rows]),
            self.env,
            dict(self.env_kwargs),
        )

    def heldout_episodes(self, heldout_fraction: float, seed: int) -> npt.NDArray[np.int64]:
        """The episode ids held out, chosen as :meth:`TransitionDataset.split` chooses them."""
        if not 0.0 < heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {heldout_fraction}")
        ids = np.unique(self.episode)
        if len(ids) < 2:
            raise ValueError(f"need at least 2 episodes to split, got {len(ids)}")
        rng = np.random.default_rng(seed)
        count = min(len(ids) - 1, max(1, round(heldout_fraction * len(ids))))
        return np.sort(rng.choice(ids, size=count, replace=False))

    def split(
        self, heldout_fraction: float = 0.1, seed: int = 0
    ) -> tuple[MappedSplit, TransitionDataset]:
        """``(train, heldout)``: the training episodes as a :class:`MappedSplit` (nothing
        loaded) and the held-out episodes in memory."""
        held = self.heldout_episodes(heldout_fraction, seed)
        is_held = np.isin(self.episode, held)
        return MappedSplit(self, ~is_held), self.rows_of(np.flatnonzero(is_held))


class MappedSplit:
    """The training part of a :class:`MappedTransitions`: its rows are ``mask``'s."""

    def __init__(self, data: MappedTransitions, mask: npt.NDArray[np.bool_]) -> None:
        self.data, self.mask = data, mask
        self.spec = data.spec

    def __len__(self) -> int:
        return int(self.mask.sum())

    def normalization_sample(
        self, seed: int, limit: int = NORMALIZATION_ROWS
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """``(obs, next_obs)`` of every training transition, or of ``limit`` of them drawn
        with ``seed`` when there are more (for the models' input standardisation)."""
        rows = np.flatnonzero(self.mask)
        if len(rows) > limit:
            rows = np.sort(np.random.default_rng(seed).choice(rows, size=limit, replace=False))
        return self.data.obs(rows), self.data.next_obs(rows)


def _compact(rows: npt.NDArray[np.int64]) -> npt.NDArray[Any]:
    """Row numbers as int32 where they fit (half the memory of int64 at 30M rows)."""
    return rows.astype(np.int32) if len(rows) and rows[-1] < 2**31 else rows


class MappedSegmentSampler(SeededStream):
    """:class:`~cdl.data.SegmentSampler` over a :class:`MappedSplit`: random ``H``-step
    segments of single training episodes, gathered from the memory maps (the same interface:
    ``sample``, ``sample_transitions``, ``state``)."""

    def __init__(self, split: MappedSplit, horizon: int, seed: int = 0) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        data = split.data
        self.dataset, self.horizon = split, horizon
        ep, index = data.episode, data.obs_index
        n = len(ep) - horizon + 1
        if n > 0:
            # A segment lies in one episode and one run of consecutive states.
            same = (ep[:n] == ep[horizon - 1 :]) & (index[horizon - 1 :] - index[:n] == horizon - 1)
            ok = same & split.mask[:n]
            self.starts = _compact(np.flatnonzero(ok))
        else:
            self.starts = np.zeros(0, dtype=np.int64)
        if len(self.starts) == 0:
            raise ValueError(f"no training episode has {horizon} consecutive steps")
        self.rows = _compact(np.flatnonzero(split.mask))
        self.rng = np.random.default_rng(seed)

    def sample(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        data = self.dataset.data
        starts = self.starts[self.rng.integers(0, len(self.starts), size=batch_size)]
        first = data.obs_index[starts]
        obs = data.states[first[:, None] + np.arange(self.horizon + 1)]
        actions = data.action[starts[:, None] + np.arange(self.horizon)]
        return torch.from_numpy(np.ascontiguousarray(obs)), torch.from_numpy(
            np.ascontiguousarray(actions)
        )

    def sample_transitions(
        self, batch_size: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        data = self.dataset.data
        rows = self.rows[self.rng.integers(0, len(self.rows), size=batch_size)]
        return (
            torch.from_numpy(data.obs(rows)),
            torch.from_numpy(np.ascontiguousarray(data.action[rows])),
            torch.from_numpy(data.next_obs(rows)),
        )
