"""Checkpoints of a run directory: written completely, then pointed at (atomic), and restored
exactly.

``DIR/checkpoints/step-N/`` holds ``model.safetensors`` + ``model.json`` (the raw weights, what a
resumed run continues from) and ``state.pt`` (optimizer, torch RNG, sampler states, step, wall
time, the weights' running average); a finished run that averaged its weights also has
``final_model.safetensors`` + ``.json``, the model it returned. ``DIR/checkpoint`` names the
newest complete checkpoint and is written last.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from cdl._io import atomic_write
from cdl.data import SegmentSampler
from cdl.models import DynamicsModel
from cdl.optim import WeightAverage

__all__ = ["Restored", "checkpoint_dir", "load_run", "restore", "save_checkpoint"]


def checkpoint_dir(run_dir: Path) -> Path | None:
    """The newest complete checkpoint of ``run_dir``, or ``None``."""
    pointer = run_dir / "checkpoint"
    if not pointer.exists():
        return None
    path = run_dir / "checkpoints" / pointer.read_text().strip()
    return path if path.exists() else None


def save_checkpoint(
    run_dir: Path,
    model: DynamicsModel,
    optimizer: torch.optim.Optimizer,
    samplers: dict[str, SegmentSampler],
    step: int,
    wall_time: float,
    averager: WeightAverage | None = None,
    final_model: DynamicsModel | None = None,
) -> None:
    """Write ``checkpoints/step-N`` completely, then point ``checkpoint`` at it and remove the
    previous one. ``final_model``, where training ended with averaged weights, goes beside the
    raw weights as ``final_model``."""
    name = f"step-{step:09d}"
    root = run_dir / "checkpoints"
    tmp = root / (name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / "model")
    if final_model is not None:
        final_model.save(tmp / "final_model")
    state: dict[str, Any] = {
        "step": step,
        "wall_time": wall_time,
        "optimizer": optimizer.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "samplers": {k: s.state for k, s in samplers.items()},
    }
    if averager is not None:
        state["weight_average"] = averager.state
    torch.save(state, tmp / "state.pt")
    final = root / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    previous = checkpoint_dir(run_dir)
    atomic_write(run_dir / "checkpoint", name)
    if previous is not None and previous != final:
        shutil.rmtree(previous, ignore_errors=True)


@dataclass
class Restored:
    """Where a resumed run continues: the update index and the training wall time so far."""

    step: int
    wall_time: float


def restore(
    run_dir: Path,
    model: DynamicsModel,
    optimizer: torch.optim.Optimizer,
    samplers: dict[str, SegmentSampler],
    averager: WeightAverage | None,
) -> Restored:
    """Load the newest checkpoint of ``run_dir`` into the given objects (in place)."""
    path = checkpoint_dir(run_dir)
    if path is None:
        raise ValueError(f"{run_dir} has no checkpoint to resume from")
    loaded = DynamicsModel.load(path / "model")
    if loaded.spec != model.spec or type(loaded) is not type(model):
        raise ValueError(f"checkpoint {path} does not match the env or method of the run")
    model.load_state_dict(loaded.state_dict())
    state = torch.load(path / "state.pt", weights_only=False)
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["torch_rng"])
    for key, sampler in samplers.items():
        sampler.state = state["samplers"][key]
    if averager is not None and "weight_average" in state:
        averager.state = state["weight_average"]
    return Restored(int(state["step"]), float(state["wall_time"]))


def load_run(run_dir: str | os.PathLike[str]) -> DynamicsModel:
    """The model of a run directory's newest checkpoint: the returned model of a finished run
    (with averaged weights where the run averaged them), else the weights of the last
    checkpoint."""
    path = checkpoint_dir(Path(run_dir))
    if path is None:
        raise ValueError(f"{run_dir} has no checkpoint (no 'checkpoint' file)")
    final = path / "final_model"
    if final.with_suffix(".json").exists():
        return DynamicsModel.load(final)
    return DynamicsModel.load(path / "model")
