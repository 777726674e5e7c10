"""The run directory of a task-learning run (``cdl task --out DIR``): its identity, its
checkpoints and their exact restoration.

Layout (``DIR``, locked for the run's life by :class:`cdl._io.DirLock`, one writer)::

    DIR/task_config.json       the TaskConfig (written first)
    DIR/run.json               the run's identity (below)
    DIR/checkpoints/step-N/    predictor.safetensors (the reward predictor's weights) and
                               state.pt (Adam state, torch RNG, the minibatch generator's state,
                               the stored transitions, the finished episodes' rewards, the
                               losses, the learning curve so far, step, wall time, identity);
                               manifest.json (SHA-256 of each, written last)
    DIR/checkpoint             name of the newest complete checkpoint (written last, atomically)
    DIR/tb/                    TensorBoard logs of the learning curve
    DIR/result.json, curve.png, rewards.png, agent.safetensors + agent.json
                               written after the final checkpoint; result.json carries the
                               identity

The identity is ``run_id`` (a digest of the config's fields but :data:`RESUMABLE`),
``model_weights`` (a digest of the ``manifest.json`` of the model run's checkpoint, which lists
the SHA-256 of the frozen weights) and ``env_params`` (a digest of the model run's
``env_params.npz``). A resumed run whose model or environment changed, or whose checkpoint was
stored for another identity, is refused with an error naming the file.

The checkpoints share the training runs' layout and helpers (:mod:`cdl.train.checkpoint`: the
pointer written last, the manifest, ``weights_only=True`` loading of ``state.pt``).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cdl._io import atomic_json, atomic_write
from cdl.models.base import check_finite, read_json
from cdl.tasks.config import TaskConfig
from cdl.train.checkpoint import MANIFEST, checkpoint_dir, read_state, verify, write_checkpoint
from cdl.train.run_dir import params_digest

__all__ = [
    "CONFIG",
    "RESUMABLE",
    "RUN_FILES",
    "TaskIdentity",
    "TaskRestored",
    "config_difference",
    "identity",
    "prepare",
    "restore",
    "save",
]

CONFIG = "task_config.json"
"""The file of a task run directory that holds its :class:`~cdl.tasks.TaskConfig`."""

RESUMABLE = ("model", "out", "progress", "checkpoint_minutes", "checkpoint_every")
"""The fields a resumed task run may change (``model``: the model run may have moved; its
weights must be the same, ``model_weights`` of the identity)."""

RUN_FILES = (
    CONFIG,
    "run.json",
    "checkpoints",
    "checkpoint",
    "tb",
    "result.json",
    "curve.png",
    "rewards.png",
    "agent.safetensors",
    "agent.json",
)
"""What a task run writes in its directory (``overwrite`` removes exactly these)."""

_RESTART = ("checkpoints", "checkpoint", "result.json", "curve.png", "rewards.png")
"""What a run of the same config removes when it starts again from step 0."""

TaskIdentity = dict[str, str | None]
"""``{"run_id": ..., "model_weights": ..., "env_params": ...}`` (module docstring)."""

_STATE_KEYS = ("store", "finished", "losses", "curve")


def _plain(config: TaskConfig) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(json.dumps(config.to_dict()))
    return data


def run_id(config: TaskConfig) -> str:
    """A digest of ``config``'s fields but :data:`RESUMABLE`."""
    fields = {k: v for k, v in _plain(config).items() if k not in RESUMABLE}
    if fields.get("random_steps") == 0:
        del fields["random_steps"]  # added later: at its default, earlier runs keep their ids
    text = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def identity(
    config: TaskConfig, model_checkpoint: Path, params: dict[str, npt.NDArray[Any]] | None
) -> TaskIdentity:
    """The identity of the task run of ``config`` with the model of checkpoint directory
    ``model_checkpoint`` on an env with ``params``."""
    manifest = model_checkpoint / MANIFEST
    return {
        "run_id": run_id(config),
        "model_weights": hashlib.sha256(manifest.read_bytes()).hexdigest()[:20],
        "env_params": params_digest(params),
    }


def read_config(run_dir: Path) -> TaskConfig:
    """The :class:`~cdl.tasks.TaskConfig` stored in ``run_dir``; ``ValueError`` naming the
    file when it is missing or not a valid config. A config without ``reward_input`` is of a
    run that predates the field, whose predictor read the current state."""
    path = run_dir / CONFIG
    if not path.exists():
        raise ValueError(f"{run_dir} is not a task run: {path} does not exist")
    data = read_json(path, "a task config")
    if isinstance(data, dict) and "model" in data:
        # Written before the field existed, when the predictor read only the current state.
        data.setdefault("reward_input", "current")
    try:
        return TaskConfig.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a valid task config ({exc})") from exc


def config_difference(stored: TaskConfig, config: TaskConfig) -> list[str]:
    """``"field: stored there, given here"`` for each field but :data:`RESUMABLE` that
    differs."""
    mine, theirs = _plain(config), _plain(stored)
    return [
        f"{k}: {theirs.get(k)!r} there, {mine[k]!r} here"
        for k in mine
        if k not in RESUMABLE and mine[k] != theirs.get(k)
    ]


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _clear(run_dir: Path, names: tuple[str, ...]) -> None:
    for name in names:
        _remove(run_dir / name)
        for stray in run_dir.glob(f".{name}.*.tmp"):
            stray.unlink(missing_ok=True)


def _read_identity(run_dir: Path) -> TaskIdentity | None:
    path = run_dir / "run.json"
    if not path.exists():
        return None
    data = read_json(path, "a task run identity")
    if set(data) != {"run_id", "model_weights", "env_params"}:
        raise ValueError(f"{path}: not a task run identity (keys {sorted(data)})")
    return {k: data[k] for k in ("run_id", "model_weights", "env_params")}


def prepare(
    config: TaskConfig, run_dir: Path, ident: TaskIdentity, resume: bool, overwrite: bool
) -> None:
    """Set up ``run_dir`` for the task run of ``config`` with identity ``ident`` (the caller
    holds its lock). With ``resume`` the stored config must match (but :data:`RESUMABLE`) and
    ``run.json`` must record ``ident``; without it a directory with a run of another config, a
    training run or stray run files is refused unless ``overwrite``, and a run of the same
    config starts again from step 0."""
    config_path = run_dir / CONFIG
    training = run_dir / "train_config.json"
    if training.exists():
        raise ValueError(
            f"{training} exists: {run_dir} is a training run directory; give the task run "
            "its own --out"
        )
    if resume:
        if overwrite:
            raise ValueError("resume and overwrite exclude each other")
        diff = config_difference(read_config(run_dir), config)
        if diff:
            raise ValueError(
                f"config differs from the stored task run {run_dir}: {'; '.join(diff)}"
            )
        recorded = _read_identity(run_dir)
        if recorded is not None and recorded != ident:
            changed = [k for k in ident if recorded.get(k) != ident[k]]
            raise ValueError(
                f"{run_dir / 'run.json'} records another run ({', '.join(changed)} differ: "
                f"{recorded} there, {ident} here): the model's weights or environment changed "
                "since the run started"
            )
        atomic_json(config_path, config.to_dict())  # the resumable fields as given now
        atomic_json(run_dir / "run.json", ident)
        return
    if overwrite:
        _clear(run_dir, RUN_FILES)
    elif config_path.exists():
        try:
            stored = read_config(run_dir)
        except ValueError as exc:
            raise ValueError(f"{exc}; start the run again with overwrite (--overwrite)") from exc
        diff = config_difference(stored, config)
        if diff:
            raise ValueError(
                f"{run_dir} holds a task run of another config ({'; '.join(diff)}): choose "
                "another out directory, or overwrite it (--overwrite)"
            )
        _clear(run_dir, _RESTART)
    else:
        present = sorted(p.name for p in run_dir.iterdir() if p.name in RUN_FILES)
        if present:
            raise ValueError(
                f"{run_dir / present[0]} belongs to a run without {CONFIG} (the directory holds "
                f"{', '.join(present)}): choose another out directory, or overwrite it "
                "(--overwrite)"
            )
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_json(config_path, config.to_dict())
    atomic_json(run_dir / "run.json", ident)


def save(
    run_dir: Path,
    predictor: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    generator: np.random.Generator,
    step: int,
    wall_time: float,
    ident: TaskIdentity,
    loop: dict[str, Any],
) -> None:
    """Write the checkpoint of ``step`` (module docstring). ``loop`` holds the loop's own
    state: ``store`` (tensors of the stored transitions), ``finished`` and ``losses`` (float
    lists) and ``curve`` (the points so far)."""
    from safetensors.torch import save as save_tensors

    state: dict[str, Any] = {
        "step": step,
        "wall_time": wall_time,
        "optimizer": optimizer.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "samplers": {"reward_batches": generator.bit_generator.state},
        "identity": dict(ident),
        "store": {k: v.clone() for k, v in loop["store"].items()},
        "finished": torch.tensor(loop["finished"], dtype=torch.float64),
        "losses": torch.tensor(loop["losses"], dtype=torch.float64),
        "curve": [dict(p) for p in loop["curve"]],
    }
    weights = {k: v.detach().contiguous() for k, v in predictor.state_dict().items()}

    def files(tmp: Path) -> None:
        atomic_write(tmp / "predictor.safetensors", save_tensors(weights))
        atomic_write(tmp / "state.pt", lambda fh: torch.save(state, fh))

    write_checkpoint(run_dir, step, files)


class TaskRestored:
    """Where a resumed task run continues: the step, the wall time so far and the loop's
    state (as :func:`save` took it)."""

    def __init__(self, step: int, wall_time: float, loop: dict[str, Any]) -> None:
        self.step, self.wall_time, self.loop = step, wall_time, loop


def restore(
    run_dir: Path,
    predictor: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    generator: np.random.Generator,
    ident: TaskIdentity,
) -> TaskRestored | None:
    """Load the newest checkpoint of ``run_dir`` into the given objects (in place) and return
    the loop's state; ``None`` when the run has no checkpoint yet. A checkpoint of another
    identity, a changed file or non-finite values are refused naming the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = checkpoint_dir(run_dir)
    if path is None:
        return None
    verify(path)
    state_path = path / "state.pt"
    state = read_state(state_path)
    stored = state.get("identity") or {}
    if stored != ident:
        raise ValueError(
            f"{state_path}: the checkpoint belongs to another run (identity {stored}, this run "
            f"{ident})"
        )
    missing = [k for k in _STATE_KEYS if k not in state]
    if missing:
        raise ValueError(f"{state_path}: not a task checkpoint state (missing {missing})")
    weights_path = path / "predictor.safetensors"
    try:
        weights = load_file(str(weights_path))
    except (OSError, SafetensorError) as exc:
        raise ValueError(f"{weights_path}: not readable ({exc})") from exc
    check_finite(weights, weights_path)
    store = state["store"]
    if not isinstance(store, dict) or not all(isinstance(v, torch.Tensor) for v in store.values()):
        raise ValueError(f"{state_path}: 'store' is not a dict of tensors")
    check_finite(store, state_path)
    try:
        predictor.load_state_dict(weights)
        optimizer.load_state_dict(state["optimizer"])
        generator.bit_generator.state = state["samplers"]["reward_batches"]
        torch.set_rng_state(state["torch_rng"])
        step, wall_time = int(state["step"]), float(state["wall_time"])
        loop = {
            "store": store,
            "finished": [float(x) for x in state["finished"].tolist()],
            "losses": [float(x) for x in state["losses"].tolist()],
            "curve": [dict(p) for p in state["curve"]],
        }
    except (AttributeError, KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{state_path}: does not fit the run ({exc})") from exc
    if step < 0 or not wall_time >= 0:
        raise ValueError(f"{state_path}: invalid step {step} or wall time {wall_time}")
    return TaskRestored(step, wall_time, loop)
