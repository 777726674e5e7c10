"""Parallel, resumable, chunked transition collection in the manipulation env.

``collect(out, transitions, workers)`` runs the :class:`~cdl.envs.manipulation.skills.UniformPolicy`
in ``workers`` processes, each with its own robosuite scene, and writes the project's transition
dataset format::

    OUT/spec.json          {"variables": VariableSpec.to_dict(), "env": "manipulation",
                            "env_kwargs": {"horizon": H, "robot": "UR5e"}, "complete": false}
                           while collecting; when every chunk is there, rewritten with
                           "complete": true and the manifest "chunks": [{"file": ..., "rows":
                           n}, ...], which the reader checks (cdl.data.dataset)
    OUT/collect.json       the collection settings (checked on resume)
    OUT/chunk-000000.npz   obs float32 [n, 23], action float32 [n, 4], next_obs float32 [n, 23],
                           episode int64 [n]

The dataset is cut into chunks of ``episodes_per_chunk`` episodes of ``horizon`` steps (the last
chunk is shortened to give exactly ``transitions`` rows). Chunk ``k`` holds episodes
``k * episodes_per_chunk ...``; episode ``e`` is fully determined by ``(seed, e)``: its scene and
policy streams come from ``numpy.random.SeedSequence([seed, e])``. So the dataset does not depend
on the number of workers or on which worker wrote which chunk, and a rerun of the same command
after a crash only collects the chunks that are missing (each chunk is written to a temporary
name and ``os.replace``-d into place: a crash loses at most the chunks in flight, one per worker).
``next_obs`` is always the true successor (episodes end by truncation; no autoreset state).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import queue
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cdl._io import DirLock, atomic_json, atomic_savez

__all__ = ["CollectResult", "CollectSettings", "chunk_path", "collect", "collect_chunk"]

ENV_NAME = "manipulation"
POLICY = "uniform"


@dataclass(frozen=True)
class CollectSettings:
    """What determines the dataset's content (stored in ``collect.json``)."""

    seed: int = 0
    episodes_per_chunk: int = 4
    horizon: int = 250
    robot: str = "UR5e"
    policy: str = POLICY

    @property
    def chunk_rows(self) -> int:
        return self.episodes_per_chunk * self.horizon


@dataclass(frozen=True)
class CollectResult:
    """Summary of one :func:`collect` call."""

    out: Path
    transitions: int
    chunks: int
    collected_chunks: int
    """Chunks written by this call (the rest existed already)."""
    collected_rows: int
    seconds: float
    steady_transitions_per_second: float
    """Rate once every worker has delivered its first episode (start-up excluded; 0 when no
    episode ended after that)."""
    cpu_seconds: float
    """CPU time spent collecting (this process for ``workers == 1``, else the workers; scene
    start-up excluded): ``collected_rows / cpu_seconds`` stays flat with more workers when
    nothing serialises them, whatever else the machine runs."""

    @property
    def transitions_per_second(self) -> float:
        """Rate of this call's new transitions (worker start-up included)."""
        return self.collected_rows / self.seconds if self.seconds > 0 else 0.0


def chunk_path(out: Path, index: int) -> Path:
    return out / f"chunk-{index:06d}.npz"


def _chunk_rows(settings: CollectSettings, transitions: int, index: int) -> int:
    return min(settings.chunk_rows, transitions - index * settings.chunk_rows)


def collect_chunk(
    scene: Any, settings: CollectSettings, index: int, rows: int, report: Any = None
) -> dict[str, npt.NDArray[Any]]:
    """The first ``rows`` transitions of chunk ``index`` (a dict of the chunk's arrays).

    ``scene`` is a :class:`~cdl.envs.manipulation.scene.TableTopScene`; ``report(n)`` (optional)
    is called with the number of rows after every episode.
    """
    from cdl.envs.manipulation.skills import UniformPolicy

    obs = np.empty((rows, 23), dtype=np.float32)
    action = np.empty((rows, 4), dtype=np.float32)
    next_obs = np.empty((rows, 23), dtype=np.float32)
    episode = np.empty(rows, dtype=np.int64)
    state = np.empty(23)
    n = 0
    e = index * settings.episodes_per_chunk
    while n < rows:
        scene_seed, policy_seed = np.random.SeedSequence([settings.seed, e]).generate_state(2)
        scene.seed_scene(int(scene_seed))
        scene.reset()
        policy = UniformPolicy(np.random.default_rng(int(policy_seed)))
        scene.state(state)
        start = n
        for _ in range(min(settings.horizon, rows - n)):
            a = policy.act(state)
            obs[n] = state
            action[n] = a
            scene.step_atomic(a.astype(np.float64))
            scene.state(state)
            next_obs[n] = state
            n += 1
        episode[start:n] = e
        e += 1
        if report is not None:
            report(n - start)
    return {"obs": obs, "action": action, "next_obs": next_obs, "episode": episode}


def _existing_rows(path: Path) -> int:
    try:
        with np.load(path) as z:
            return int(z["episode"].shape[0])
    except (OSError, ValueError, KeyError, EOFError):
        return -1


def _make_scene(settings: CollectSettings) -> Any:
    from cdl.envs.manipulation.scene import TableTopScene

    scene = TableTopScene(robot=settings.robot, horizon=settings.horizon)
    scene.reset()
    scene.step_atomic(np.zeros(4))  # loads the numba kernels; every episode resets the scene
    return scene


def _worker(
    settings: CollectSettings, out: str, transitions: int, tasks: Any, results: Any
) -> None:
    pid = os.getpid()
    try:
        scene = _make_scene(settings)
        cpu_start = time.process_time()
        while True:
            index = tasks.get()
            if index is None:
                break
            rows = _chunk_rows(settings, transitions, index)
            arrays = collect_chunk(
                scene, settings, index, rows, report=lambda n: results.put(("rows", (pid, n)))
            )
            atomic_savez(chunk_path(Path(out), index), **arrays)
            results.put(("chunk", index))
        results.put(("exit", time.process_time() - cpu_start))
    except BaseException:
        results.put(("error", traceback.format_exc()))


def _prepare(out: Path, settings: CollectSettings) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".chunk-*.npz.tmp-*"):  # chunks in flight when a run was killed
        stale.unlink()
    meta = out / "collect.json"
    wanted = asdict(settings)
    if meta.exists():
        found = json.loads(meta.read_text())
        if found != wanted:
            raise ValueError(
                f"{out} holds a dataset collected with other settings {found}; "
                f"this call uses {wanted} (choose another --out or the same settings)"
            )
    else:
        atomic_json(meta, wanted)
    atomic_json(out / "spec.json", _spec(settings, None))


def _spec(settings: CollectSettings, chunks: list[tuple[str, int]] | None) -> dict[str, Any]:
    """``spec.json``: incomplete without ``chunks``, else with their manifest (the format of
    :func:`cdl.data.dataset.write_spec`, which this package does not import)."""
    from cdl.envs.manipulation.env import variables

    spec: dict[str, Any] = {
        "variables": variables().to_dict(),
        "env": ENV_NAME,
        "env_kwargs": {"horizon": settings.horizon, "robot": settings.robot},
        "complete": chunks is not None,
    }
    if chunks is not None:
        spec["chunks"] = [{"file": name, "rows": rows} for name, rows in chunks]
    return spec


def collect(
    out: str | os.PathLike[str],
    transitions: int,
    workers: int = 1,
    *,
    seed: int = 0,
    episodes_per_chunk: int = 4,
    horizon: int = 250,
    robot: str = "UR5e",
    progress: bool = True,
) -> CollectResult:
    """Collect ``transitions`` Uniform-policy transitions into ``out`` (see the module docstring).

    ``workers == 1`` collects in this process; more start that many worker processes. Raises
    ``ValueError`` for bad arguments or an ``out`` collected with other settings, and
    ``RuntimeError`` (with the worker's traceback) if a worker fails.
    """
    for name, value, low in (
        ("transitions", transitions, 1),
        ("workers", workers, 1),
        ("episodes_per_chunk", episodes_per_chunk, 1),
        ("horizon", horizon, 1),
        ("seed", seed, 0),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value < low:
            raise ValueError(f"{name} must be >= {low}, got {value}")
    settings = CollectSettings(int(seed), int(episodes_per_chunk), int(horizon), robot)
    path = Path(out)
    with DirLock(path, "dataset"):  # one writer: a second collector is refused, naming the PID
        return _collect(path, settings, int(transitions), int(workers), progress)


def _collect(
    path: Path, settings: CollectSettings, transitions: int, workers: int, progress: bool
) -> CollectResult:
    """:func:`collect` into ``path``, whose lock the caller holds."""
    _prepare(path, settings)
    chunks = math.ceil(transitions / settings.chunk_rows)
    missing = [
        k
        for k in range(chunks)
        if _existing_rows(chunk_path(path, k)) != _chunk_rows(settings, transitions, k)
    ]
    done_rows = transitions - sum(_chunk_rows(settings, transitions, k) for k in missing)
    start = time.perf_counter()
    serial = workers == 1 or len(missing) <= 1
    meter = _Meter(_progress_bar(transitions, done_rows, progress), 1 if serial else workers)
    try:
        if serial:
            scene = _make_scene(settings)
            cpu_start = time.process_time()
            for k in missing:
                rows = _chunk_rows(settings, transitions, k)
                atomic_savez(
                    chunk_path(path, k), **collect_chunk(scene, settings, k, rows, meter.update)
                )
            scene.close()
            cpu = time.process_time() - cpu_start
        else:
            cpu = _collect_parallel(path, settings, transitions, missing, workers, meter)
    finally:
        meter.close()
    manifest = [
        (chunk_path(path, k).name, _chunk_rows(settings, transitions, k)) for k in range(chunks)
    ]
    found = {name: _existing_rows(path / name) for name, _ in manifest}
    wrong = [name for name, rows in manifest if found[name] != rows]
    if wrong:
        raise RuntimeError(f"{path}: chunk(s) {wrong} missing or short after collection")
    atomic_json(path / "spec.json", _spec(settings, manifest))
    return CollectResult(
        out=path,
        transitions=transitions,
        chunks=chunks,
        collected_chunks=len(missing),
        collected_rows=transitions - done_rows,
        seconds=time.perf_counter() - start,
        steady_transitions_per_second=meter.steady_rate(),
        cpu_seconds=cpu,
    )


def _collect_parallel(
    out: Path,
    settings: CollectSettings,
    transitions: int,
    missing: list[int],
    workers: int,
    meter: _Meter,
) -> float:
    """Run the workers; return their total CPU time."""
    ctx = mp.get_context("spawn")
    tasks: Any = ctx.Queue()
    results: Any = ctx.Queue()
    workers = meter.workers = min(workers, len(missing))
    for k in missing:
        tasks.put(k)
    for _ in range(workers):
        tasks.put(None)
    procs = [
        ctx.Process(
            target=_worker, args=(settings, str(out), transitions, tasks, results), daemon=True
        )
        for _ in range(workers)
    ]
    for p in procs:
        p.start()
    running = workers
    cpu = 0.0
    try:
        while running:
            try:
                kind, value = results.get(timeout=5.0)
            except queue.Empty:
                dead = [p for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise RuntimeError(
                        f"collection worker {dead[0].pid} died with exit code {dead[0].exitcode}"
                    ) from None
                continue
            if kind == "rows":
                meter.update(value[1], source=value[0])
            elif kind == "exit":
                running -= 1
                cpu += value
            elif kind == "error":
                raise RuntimeError(f"a collection worker failed:\n{value}")
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()
    return cpu


class _Meter:
    """The progress bar, and the steady-state rate: rows delivered after every worker has
    delivered its first episode, over the time since that moment."""

    def __init__(self, bar: Any, workers: int) -> None:
        self.bar = bar
        self.workers = workers
        self.sources: set[int] = set()
        self.ready_at: float | None = None
        self.rows_after = 0

    def update(self, n: int, source: int = 0) -> None:
        self.bar.update(n)
        if self.ready_at is not None:
            self.rows_after += n
            return
        self.sources.add(source)
        if len(self.sources) >= self.workers:
            self.ready_at = time.perf_counter()

    def steady_rate(self) -> float:
        if self.ready_at is None or self.rows_after == 0:
            return 0.0
        return self.rows_after / (time.perf_counter() - self.ready_at)

    def close(self) -> None:
        self.bar.close()


def _progress_bar(total: int, initial: int, enabled: bool) -> Any:
    from cdl._progress import progress

    return progress(
        total,
        initial=initial,
        enabled=enabled,
        unit=" transitions",
        unit_scale=True,
        smoothing=0.05,
        desc="collect manipulation",
    )
