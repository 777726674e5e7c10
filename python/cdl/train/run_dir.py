"""A run directory's environment and data: build (or rebuild) the env, collect or load the
transitions, and check that a resumed config matches the stored one.

``DIR/train_config.json`` (the :class:`~cdl.train.TrainConfig`), ``DIR/env_params.npz`` (the
env's exported mechanism, chemical CPTs, to rebuild it exactly) and ``DIR/data/`` (the dataset,
collected into ``data.partial/`` and renamed when complete).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from cdl._io import atomic_savez
from cdl.data import TransitionDataset, collect
from cdl.envs.registry import load_params
from cdl.train.config import RESUMABLE, TrainConfig

__all__ = ["build_env", "check_resume", "load_or_collect"]


def build_env(config: TrainConfig, run_dir: Path | None) -> Any:
    """The env of the run; rebuilt from ``env_params.npz`` when the run directory has one."""
    params_path = run_dir / "env_params.npz" if run_dir is not None else None
    params = load_params(params_path) if params_path is not None and params_path.exists() else None
    return config.family().build(config.collect_envs, config.seed, config.env_arguments(), params)


def load_or_collect(config: TrainConfig, env: Any, run_dir: Path | None) -> TransitionDataset:
    """The run's dataset: ``config.data``, or ``DIR/data``, or collected now with the env's
    default policy (into ``DIR/data.partial``, renamed once complete, so a crash never leaves a
    partial dataset where a later run would load it; ``env_params.npz`` is written first)."""
    data_dir = Path(config.data) if config.data else (run_dir / "data" if run_dir else None)
    if data_dir is not None and (data_dir / "spec.json").exists():
        return TransitionDataset.load(data_dir)
    if config.data:
        raise ValueError(f"data={config.data!r} is not a transition dataset directory")
    family = config.family()
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        export = getattr(env, "export_params", None)
        if export is not None:
            atomic_savez(run_dir / "env_params.npz", **dict(export()))
    partial = data_dir.with_name(data_dir.name + ".partial") if data_dir else None
    if partial is not None:
        shutil.rmtree(partial, ignore_errors=True)
    dataset = collect(
        env,
        config.num_transitions or family.default_transitions,
        policy=family.default_policy,
        seed=config.seed,
        out_dir=partial,
        env_name=config.env,
        env_kwargs=config.env_arguments(),
    )
    if partial is not None and data_dir is not None:
        os.replace(partial, data_dir)
    return dataset


def check_resume(config: TrainConfig, run_dir: Path) -> None:
    """Raise ``ValueError`` naming the fields where ``config`` differs from the run stored in
    ``run_dir`` (but :data:`RESUMABLE`)."""
    stored = TrainConfig.from_run(run_dir)
    # Compare as JSON (tuples and lists alike), as the stored config was written.
    mine, theirs = (json.loads(json.dumps(c.to_dict())) for c in (config, stored))
    diff = [k for k in mine if k not in RESUMABLE and mine[k] != theirs[k]]
    if diff:
        raise ValueError(f"config differs from the stored run {run_dir} in {diff}")
