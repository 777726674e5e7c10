"""Checkpoints of a run directory: written completely, then pointed at (atomic), restored
exactly, and loaded without running code from the run directory.

``DIR/checkpoints/step-N/`` holds ``model.safetensors`` + ``model.json`` (the raw weights, what a
resumed run continues from) and ``state.pt`` (optimizer, torch RNG, sampler states, step, wall
time, the weights' running average, and the identity of the run it belongs to; on a cuda device
also that device's generator state); a finished run
that averaged its weights also has ``final_model.safetensors`` + ``.json``, the model it
returned; ``manifest.json``, written last, lists the SHA-256 of each of them, so that a changed
or corrupted file is refused. ``DIR/checkpoint`` names the newest complete checkpoint and is
written last.

Device independence: every tensor of a checkpoint is stored on the CPU and loaded onto the
device of the run that resumes it, so a checkpoint written on one device (``TrainConfig.device``)
resumes on another. Resuming on the device that wrote it continues the random streams exactly.

Safe loading: ``state.pt`` holds only tensors and plain Python values (numpy generator states
are dicts of ints and strings), so it is read with ``torch.load(..., weights_only=True)``, which
refuses any pickled object that is not one of those (a planted ``__reduce__`` payload is
refused, not run). The pointer must be a plain ``step-NNNNNNNNN`` name of a directory inside
``DIR/checkpoints``. Weights and optimizer state with NaN or infinite values are refused.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from cdl._io import atomic_json, atomic_write
from cdl.data import SegmentSampler
from cdl.data.mapped import MappedSegmentSampler
from cdl.models import DynamicsModel
from cdl.models.base import check_finite, read_json
from cdl.optim import WeightAverage

__all__ = [
    "Restored",
    "checkpoint_dir",
    "load_run",
    "read_state",
    "restore",
    "save_checkpoint",
    "verify",
    "write_checkpoint",
]

POINTER = "checkpoint"
"""The file of a run directory that names its newest complete checkpoint."""

MANIFEST = "manifest.json"
"""The file of a checkpoint that lists the SHA-256 of each of its other files (written last)."""

_NAME = re.compile(r"step-\d{9}")


def checkpoint_dir(run_dir: Path) -> Path | None:
    """The newest complete checkpoint of ``run_dir``, or ``None`` when it has none (no
    ``checkpoint`` file). ``ValueError`` when the pointer is not a checkpoint name, leaves
    ``run_dir/checkpoints`` or names a checkpoint that does not exist."""
    pointer = Path(run_dir) / POINTER
    if not pointer.exists():
        return None
    try:
        name = pointer.read_text().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{pointer}: not readable ({exc})") from exc
    if not _NAME.fullmatch(name):
        raise ValueError(
            f"{pointer} must name a checkpoint as step-NNNNNNNNN, got {name[:80]!r}; refusing "
            "to follow it"
        )
    root = (Path(run_dir) / "checkpoints").resolve()
    path = (root / name).resolve()
    if path.parent != root:
        raise ValueError(f"{pointer} points outside {root} (to {path}); refusing to follow it")
    if not path.is_dir() and (root / f"{name}.old").is_dir():
        return root / f"{name}.old"  # interrupted while replacing a checkpoint of the same step
    if not path.is_dir():
        raise ValueError(
            f"{pointer} names {name}, but {path} does not exist; remove {pointer} to train the "
            "run again from its dataset"
        )
    return path


def save_checkpoint(
    run_dir: Path,
    model: DynamicsModel,
    optimizer: torch.optim.Optimizer,
    samplers: Mapping[str, SegmentSampler | MappedSegmentSampler],
    step: int,
    wall_time: float,
    averager: WeightAverage | None = None,
    final_model: DynamicsModel | None = None,
    identity: dict[str, str | None] | None = None,
) -> None:
    """Write ``checkpoints/step-N`` completely, then point ``checkpoint`` at it and remove the
    previous one. ``final_model``, where training ended with averaged weights, goes beside the
    raw weights as ``final_model``; ``identity`` (:func:`cdl.train.run_dir.identity`) is
    stored so that a checkpoint of another run is never resumed."""
    state: dict[str, Any] = {
        "step": step,
        "wall_time": wall_time,
        "optimizer": _on_cpu(optimizer.state_dict()),
        "torch_rng": torch.get_rng_state(),
        "samplers": {k: s.state for k, s in samplers.items()},
        "identity": dict(identity or {}),
    }
    device = _device_of(model)
    if device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(device)
    if averager is not None:
        state["weight_average"] = averager.state

    def files(tmp: Path) -> None:
        model.save(tmp / "model")
        if final_model is not None:
            final_model.save(tmp / "final_model")
        atomic_write(tmp / "state.pt", lambda fh: torch.save(state, fh))

    write_checkpoint(run_dir, step, files)


def _device_of(model: DynamicsModel) -> torch.device:
    """The device of ``model``'s parameters (the CPU for a model without any)."""
    first = next(iter(model.parameters()), None)
    return first.device if first is not None else torch.device("cpu")


def _on_cpu(value: Any) -> Any:
    """``value`` with every tensor nested in dicts, lists and tuples on the CPU; ``value``
    itself (the same objects) where they all are already."""
    if isinstance(value, torch.Tensor):
        return value if value.is_cpu else value.cpu()
    if isinstance(value, dict):
        items = {k: _on_cpu(v) for k, v in value.items()}
        return value if all(items[k] is v for k, v in value.items()) else items
    if isinstance(value, (list, tuple)):
        moved = [_on_cpu(v) for v in value]
        if all(a is b for a, b in zip(moved, value, strict=True)):
            return value
        return moved if isinstance(value, list) else tuple(moved)
    return value


def write_checkpoint(run_dir: Path, step: int, files: Callable[[Path], None]) -> Path:
    """Write ``checkpoints/step-N`` completely (``files(directory)`` writes its files, then
    ``manifest.json`` lists their SHA-256), then point ``checkpoint`` at it and remove the
    previous one; returns the checkpoint's directory. The layout every run directory of the
    package shares (training runs here, task runs in :mod:`cdl.tasks.run_dir`)."""
    name = f"step-{step:09d}"
    root = run_dir / "checkpoints"
    tmp = root / (name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    files(tmp)
    atomic_json(tmp / MANIFEST, {p.name: _sha256(p) for p in sorted(tmp.iterdir())})
    final = root / name
    previous = checkpoint_dir(run_dir) if (run_dir / POINTER).exists() else None
    if final.exists():
        # The same step again (a resumed run that ends where it started): swap it in.
        old = root / (name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    atomic_write(run_dir / POINTER, name)
    if previous is not None and previous != final.resolve():
        shutil.rmtree(previous, ignore_errors=True)
    return final


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def verify(path: Path) -> None:
    """``ValueError`` naming the file unless every file of checkpoint ``path`` is the one its
    ``manifest.json`` lists, with the SHA-256 it records."""
    manifest_path = path / MANIFEST
    if not manifest_path.exists():
        raise ValueError(f"{manifest_path} does not exist: the checkpoint is incomplete")
    manifest = read_json(manifest_path, "a checkpoint manifest")
    files = {p.name for p in path.iterdir() if p.name != MANIFEST}
    if set(manifest) != files:
        raise ValueError(
            f"checkpoint {path} holds {sorted(files)}, its manifest lists {sorted(manifest)}"
        )
    for name, digest in manifest.items():
        if _sha256(path / name) != digest:
            raise ValueError(
                f"{path / name}: its SHA-256 does not match {manifest_path} (the file was "
                "changed or corrupted)"
            )


def _tensors(value: Any, prefix: str) -> dict[str, torch.Tensor]:
    """Every tensor nested in ``value`` by its path (for the finiteness check)."""
    if isinstance(value, torch.Tensor):
        return {prefix: value}
    out: dict[str, torch.Tensor] = {}
    if isinstance(value, dict):
        for k, v in value.items():
            out.update(_tensors(v, f"{prefix}.{k}"))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            out.update(_tensors(v, f"{prefix}[{i}]"))
    return out


def read_state(path: Path) -> dict[str, Any]:
    """A checkpoint's ``state.pt``, read with ``weights_only=True`` (no code runs);
    ``ValueError`` naming the file when it is unreadable, holds other objects, misses an entry
    or holds non-finite values."""
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise ValueError(f"{path} does not exist: the checkpoint is incomplete") from None
    except Exception as exc:  # UnpicklingError, EOFError, RuntimeError (bad zip), ...
        reason = " ".join(str(exc).split())[:300]
        raise ValueError(
            f"{path}: refused, not a checkpoint state of plain tensors and values "
            f"(torch.load weights_only=True: {type(exc).__name__}: {reason})"
        ) from exc
    missing = [
        k
        for k in ("step", "wall_time", "optimizer", "torch_rng", "samplers")
        if not isinstance(state, dict) or k not in state
    ]
    if missing:
        raise ValueError(f"{path}: not a checkpoint state (missing {missing})")
    check_finite(_tensors(state["optimizer"], "optimizer"), path)
    check_finite(_tensors(state.get("weight_average", {}), "weight_average"), path)
    return dict(state)


@dataclass
class Restored:
    """Where a resumed run continues: the update index and the training wall time so far."""

    step: int
    wall_time: float


def restore(
    run_dir: Path,
    model: DynamicsModel,
    optimizer: torch.optim.Optimizer,
    samplers: Mapping[str, SegmentSampler | MappedSegmentSampler],
    averager: WeightAverage | None,
    identity: dict[str, str | None] | None = None,
) -> Restored | None:
    """Load the newest checkpoint of ``run_dir`` into the given objects (in place, onto the
    devices of ``model``'s parameters and the optimizer's); ``None`` when the run has no
    checkpoint yet. With ``identity``, a checkpoint stored for another run identity is
    refused."""
    path = checkpoint_dir(run_dir)
    if path is None:
        return None
    verify(path)
    state = read_state(path / "state.pt")
    stored = state.get("identity") or {}
    if identity is not None and stored != identity:
        raise ValueError(
            f"checkpoint {path} belongs to another run (identity {stored}, this run {identity})"
        )
    loaded = DynamicsModel.load(path / "model")
    if loaded.spec != model.spec or type(loaded) is not type(model):
        raise ValueError(f"checkpoint {path} does not match the env or method of the run")
    try:
        model.load_state_dict(loaded.state_dict())
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        for key, sampler in samplers.items():
            sampler.state = state["samplers"][key]
        if averager is not None and "weight_average" in state:
            averager.state = state["weight_average"]
        device = _device_of(model)
        if "cuda_rng" in state and device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"], device)
        step, wall_time = int(state["step"]), float(state["wall_time"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path / 'state.pt'}: does not fit the run ({exc})") from exc
    if step < 0 or not wall_time >= 0:
        raise ValueError(f"{path / 'state.pt'}: invalid step {step} or wall time {wall_time}")
    return Restored(step, wall_time)


def load_run(run_dir: str | os.PathLike[str]) -> DynamicsModel:
    """The model of a run directory's newest checkpoint: the returned model of a finished run
    (with averaged weights where the run averaged them), else the weights of the last
    checkpoint. ``ValueError`` naming the file for a missing, unreadable or non-finite one."""
    path = checkpoint_dir(Path(run_dir))
    if path is None:
        raise ValueError(f"{run_dir} has no checkpoint (no 'checkpoint' file)")
    verify(path)
    final = path / "final_model"
    if final.with_suffix(".json").exists():
        return DynamicsModel.load(final)
    return DynamicsModel.load(path / "model")
