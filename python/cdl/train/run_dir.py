"""A run directory's identity, environment and data.

A run directory has one identity, fixed when the run starts and written before anything else:

1. ``DIR/train_config.json``, the :class:`~cdl.train.TrainConfig` (written first);
2. ``DIR/env_params.npz``, the env's exported mechanism (chemical CPTs), to rebuild it exactly;
3. ``DIR/run.json``: ``run_id`` (a digest of the config's fields but :data:`RESUMABLE`) and
   ``env_params`` (a digest of the arrays of ``env_params.npz``; ``null`` for an env without
   exported parameters).

Every later file carries that identity and is checked against it when read: the dataset
(``DIR/data/spec.json``'s ``"run"``), each checkpoint (``state.pt``'s ``"identity"``) and
``result.json`` (``"run"``). A file of another identity is refused with an error that names it.

:func:`prepare` is the start of a run: with ``resume`` the stored config must match (but
:data:`RESUMABLE`); without it a directory holding a run of another config is refused, naming
the differing fields, unless ``overwrite`` (which removes the run's files first); a run of the
same config starts again from step 0 (keeping its dataset when the dataset carries the same
identity). A missing ``env_params.npz`` or ``run.json`` is rebuilt from the config (the env's
construction is deterministic); a changed one is refused.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cdl._io import atomic_json, atomic_savez
from cdl.data import TransitionDataset, collect
from cdl.data.dataset import read_spec
from cdl.data.own import read_transitions
from cdl.envs.registry import load_params
from cdl.models.base import read_json
from cdl.train.config import RESUMABLE, TrainConfig

__all__ = [
    "Identity",
    "build_env",
    "check_resume",
    "config_difference",
    "env_count",
    "identity",
    "load_or_collect",
    "prepare",
    "read_identity",
    "run_id",
]

Identity = dict[str, str | None]
"""``{"run_id": ..., "env_params": ...}`` (see the module docstring)."""

RUN_FILES = (
    "train_config.json",
    "run.json",
    "env_params.npz",
    "data",
    "data.partial",
    "checkpoints",
    "checkpoint",
    "result.json",
    "graph.png",
    "tb",
)
"""What a run writes in its directory (``overwrite`` removes exactly these, and stray
temporary files of them)."""

_RESTART = ("checkpoints", "checkpoint", "result.json", "graph.png")
"""What a run of the same config removes when it starts again from step 0."""


def _plain(config: TrainConfig) -> dict[str, Any]:
    """The config's fields as JSON values (tuples and lists alike), as stored."""
    data: dict[str, Any] = json.loads(json.dumps(config.to_dict()))
    return data


LATER_FIELDS = ("variables",)
"""Fields added to :class:`TrainConfig` after runs were stored: left out of :func:`run_id` while
they hold ``None`` (their default), so the identity of an earlier run does not change."""


def run_id(config: TrainConfig) -> str:
    """A digest of ``config``'s fields but :data:`RESUMABLE`: two configs with the same
    ``run_id`` describe the same run."""
    fields = {
        k: v
        for k, v in _plain(config).items()
        if k not in RESUMABLE and not (k in LATER_FIELDS and v is None)
    }
    text = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def params_digest(params: dict[str, npt.NDArray[Any]] | None) -> str | None:
    """A digest of env parameter arrays (names, dtypes, shapes, bytes); ``None`` for none."""
    if params is None:
        return None
    h = hashlib.sha256()
    for key in sorted(params):
        a = np.ascontiguousarray(params[key])
        h.update(f"{key}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:20]


def identity(config: TrainConfig, params: dict[str, npt.NDArray[Any]] | None) -> Identity:
    """The identity of the run of ``config`` on an env with ``params``."""
    return {"run_id": run_id(config), "env_params": params_digest(params)}


def config_difference(stored: TrainConfig, config: TrainConfig) -> list[str]:
    """``"field: stored value -> this value"`` for every field (but :data:`RESUMABLE`) where
    ``config`` differs from ``stored``."""
    mine, theirs = _plain(config), _plain(stored)
    return [
        f"{k}: {theirs.get(k)!r} there, {mine[k]!r} here"
        for k in mine
        if k not in RESUMABLE and mine[k] != theirs.get(k)
    ]


def check_resume(config: TrainConfig, run_dir: Path) -> None:
    """Raise ``ValueError`` naming the fields where ``config`` differs from the run stored in
    ``run_dir`` (but :data:`RESUMABLE`)."""
    stored = TrainConfig.from_run(run_dir)
    mine, theirs = _plain(config), _plain(stored)
    diff = [k for k in mine if k not in RESUMABLE and mine[k] != theirs.get(k)]
    if diff:
        raise ValueError(
            f"config differs from the stored run {run_dir} in {diff} "
            f"({'; '.join(config_difference(stored, config))})"
        )


def read_identity(run_dir: Path) -> Identity | None:
    """``DIR/run.json`` (``None`` when the run has none yet)."""
    path = run_dir / "run.json"
    if not path.exists():
        return None
    data = read_json(path, "a run identity")
    if set(data) != {"run_id", "env_params"} or not isinstance(data["run_id"], str):
        raise ValueError(f"{path}: not a run identity (keys {sorted(data)})")
    return {"run_id": data["run_id"], "env_params": data["env_params"]}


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


def _stored_params(run_dir: Path) -> dict[str, npt.NDArray[Any]] | None:
    path = run_dir / "env_params.npz"
    if not path.exists():
        return None
    try:
        return load_params(path)
    except Exception as exc:  # BadZipFile, EOFError, OSError, ValueError (pickled arrays)
        raise ValueError(
            f"{path}: not readable ({type(exc).__name__}: {exc}); delete it to rebuild the env "
            "from the config"
        ) from exc


def env_count(config: TrainConfig) -> int:
    """How many envs a run builds: ``collect_envs`` where it may collect, one where it trains on
    given data (``config.data``) and so needs the env only for its variables, ground truth and
    parameters, which do not depend on the number of envs. (64 robosuite scenes hold about
    9 GB.)"""
    return 1 if config.data else config.collect_envs


def build_env(config: TrainConfig, run_dir: Path | None) -> Any:
    """The env of the run (:func:`env_count` of them); rebuilt from ``env_params.npz`` when the
    run directory has one."""
    params = _stored_params(run_dir) if run_dir is not None else None
    return config.family().build(env_count(config), config.seed, config.env_arguments(), params)


def _export(env: Any) -> dict[str, npt.NDArray[Any]] | None:
    export = getattr(env, "export_params", None)
    return None if export is None else {k: np.asarray(v) for k, v in dict(export()).items()}


def _write_identity(run_dir: Path, env: Any, config: TrainConfig) -> Identity:
    """Write ``env_params.npz`` (where the env exports parameters), then ``run.json``."""
    params = _export(env)
    if params is not None:
        atomic_savez(run_dir / "env_params.npz", **params)
    ident = identity(config, params)
    atomic_json(run_dir / "run.json", ident)
    return ident


def _resume_env(config: TrainConfig, run_dir: Path) -> tuple[Any, Identity]:
    """The env of a stored run and its identity, each checked against ``run.json``."""
    recorded = read_identity(run_dir)
    params = _stored_params(run_dir)
    if recorded is not None and recorded["run_id"] != run_id(config):
        raise ValueError(
            f"{run_dir / 'run.json'} records run {recorded['run_id']}, but "
            f"{run_dir / 'train_config.json'} describes run {run_id(config)}: the files are "
            "of two runs"
        )
    if params is None or recorded is None:
        # Never written (a crash right after train_config.json) or deleted: rebuilt from the
        # config, which determines the env.
        env = config.family().build(env_count(config), config.seed, config.env_arguments())
        ident = identity(config, _export(env))
        if recorded is not None and recorded != ident:
            raise ValueError(
                f"{run_dir / 'env_params.npz'} is missing and the env rebuilt from the config "
                f"has other parameters (digest {ident['env_params']}) than run.json records "
                f"({recorded['env_params']})"
            )
        return env, _write_identity(run_dir, env, config)
    ident = identity(config, params)
    if ident != recorded:
        raise ValueError(
            f"{run_dir / 'env_params.npz'} has changed: its digest is {ident['env_params']}, "
            f"{run_dir / 'run.json'} records {recorded['env_params']}"
        )
    env = config.family().build(env_count(config), config.seed, config.env_arguments(), params)
    return env, ident


def _run_files(run_dir: Path) -> list[str]:
    return sorted(p.name for p in run_dir.iterdir() if p.name in RUN_FILES)


def prepare(
    config: TrainConfig, run_dir: Path, resume: bool, overwrite: bool = False
) -> tuple[Any, Identity]:
    """Set up ``run_dir`` for the run of ``config`` (see the module docstring) and return its
    env and identity. The caller holds the directory's lock."""
    if resume:
        if overwrite:
            raise ValueError("resume and overwrite exclude each other")
        check_resume(config, run_dir)
        return _resume_env(config, run_dir)
    config_path = run_dir / "train_config.json"
    if overwrite:
        _clear(run_dir, RUN_FILES)
    elif config_path.exists():
        try:
            stored = TrainConfig.from_run(run_dir)
        except ValueError as exc:
            raise ValueError(f"{exc}; start the run again with overwrite (--overwrite)") from exc
        diff = config_difference(stored, config)
        if diff:
            raise ValueError(
                f"{run_dir} holds a run of another config ({'; '.join(diff)}): choose another "
                "out directory, or overwrite it (--overwrite)"
            )
        _clear(run_dir, _RESTART)  # the same run, started again from step 0
    elif _run_files(run_dir):
        raise ValueError(
            f"{run_dir} holds files of a run without train_config.json "
            f"({', '.join(_run_files(run_dir))}): choose another out directory, or "
            "overwrite it (--overwrite)"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_json(config_path, config.to_dict())
    env = config.family().build(env_count(config), config.seed, config.env_arguments())
    _remove(run_dir / "run.json")
    ident = _write_identity(run_dir, env, config)
    data = run_dir / "data"
    if data.exists() and not config.data and _data_identity(data) != ident:
        _clear(run_dir, ("data",))  # a dataset of an earlier identity: collected again
    return env, ident


def _data_identity(data_dir: Path) -> Any:
    try:
        return read_spec(data_dir).get("run")
    except ValueError:
        return None


def load_or_collect(
    config: TrainConfig, env: Any, run_dir: Path | None, ident: Identity | None = None
) -> TransitionDataset:
    """The run's dataset: ``config.data`` (a packed one, :mod:`cdl.data.mapped`, stays memory
    mapped), or ``DIR/data`` (which must carry the run's
    identity ``ident``), or collected now with the env's default policy (into
    ``DIR/data.partial``, renamed once complete, so a crash never leaves a partial dataset
    where a later run would load it)."""
    if config.data:
        from cdl.data.mapped import MappedTransitions, is_mapped

        if config.variables is None and is_mapped(config.data):
            return MappedTransitions(config.data)  # type: ignore[return-value]
        if config.variables is not None or not Path(config.data).is_dir():
            described = config.variables if config.variables is not None else env.variables
            return read_transitions(config.data, described)
        if not (Path(config.data) / "spec.json").exists():
            raise ValueError(f"data={config.data!r} is not a transition dataset directory")
        return TransitionDataset.load(config.data)
    family = config.family()
    data_dir = run_dir / "data" if run_dir is not None else None
    if data_dir is not None and data_dir.exists():
        found = read_spec(data_dir).get("run")
        if ident is not None and found != ident:
            raise ValueError(
                f"{data_dir} was collected for another run (identity {found}, this run "
                f"{ident}): remove it to collect the run's data again"
            )
        return TransitionDataset.load(data_dir)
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
        run=ident,
    )
    if partial is not None and data_dir is not None:
        os.replace(partial, data_dir)
    return dataset
