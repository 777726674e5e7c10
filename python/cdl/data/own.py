"""A user's own transitions: build a :class:`~cdl.data.TransitionDataset` from arrays or files.

Two layouts are understood:

* **transitions**: ``obs [N, d]``, ``actions``, ``next_obs [N, d]``; the rows of one episode
  are consecutive and in time order (``next_obs[t]`` is then ``obs[t + 1]``). Episodes come
  from ``episode_ids``, or from ``dones`` (row ``t`` ends its episode), or, given neither, from
  the data: a new episode starts wherever ``obs[t + 1] != next_obs[t]``.
* **trajectories**: ``obs [N, d]`` and ``actions`` only, one row per time step: the next state
  of row ``t`` is row ``t + 1`` of the same episode, so the last row of each episode has no
  successor and its action is unused. Episodes come from ``episode_ids`` or ``dones``, or the
  whole array is one episode.

Actions are ``[N]`` integers for a discrete action, ``[N, n]`` (or ``[N]`` for ``n = 1``) reals
for a continuous one. Without a :class:`~cdl.spec.VariableSpec`, :func:`infer_variables`
guesses one (integer-valued columns with few values are categorical); check it with
:meth:`VariableSpec.summary` before training.

Files (:func:`read_transitions`): a dataset directory (``spec.json`` + chunks, the format of
:mod:`cdl.data.dataset`); ``.npz`` with arrays ``obs``, ``action`` (or ``actions``) and
optionally ``next_obs``, ``episode`` (or ``episode_ids``), ``done`` (or ``dones``,
``terminals``); a table, ``.csv`` (read with numpy) or ``.parquet`` / ``.feather`` /
``.arrow`` (read with pyarrow, ``pip install pyarrow``), with one column per state variable
(named as the variables), the action in column ``action`` (``action_0``, ``action_1``, ...
for several dimensions, or the columns the description's ``"action": {"columns": [...]}``
names), optionally ``next_<name>`` columns for the transitions layout and an ``episode`` or
``done`` column (or the names the description gives as ``"episode"`` / ``"done"``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cdl.data.dataset import TransitionDataset
from cdl.spec import ActionSpec, Variable, VariableSpec, load_variables, read_description

__all__ = [
    "from_arrays",
    "from_episodes",
    "infer_variables",
    "load_variables",
    "read_transitions",
]

MAX_CATEGORIES = 16
""":func:`infer_variables` calls an integer-valued column with at most this many values,
all in ``0 .. k - 1``, categorical."""

TABLE_SUFFIXES = (".csv", ".parquet", ".feather", ".arrow")


def _float_array(name: str, values: Any, ndim: int | None = None) -> npt.NDArray[np.float64]:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric ({exc})") from exc
    if ndim is not None and array.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-dimensional, got shape {array.shape}")
    if not np.isfinite(array).all():
        row = int(np.argwhere(~np.isfinite(array))[0][0])
        raise ValueError(f"{name} holds NaN or infinite values (first at row {row})")
    return array


def infer_variables(
    obs: npt.ArrayLike, actions: npt.ArrayLike, names: Iterable[str] | None = None
) -> VariableSpec:
    """Guess a :class:`VariableSpec` from data: a column of ``obs`` whose values are the
    integers ``0 .. k - 1`` with ``2 <= k <= MAX_CATEGORIES`` is categorical, any other
    continuous; a 1-d integer-valued ``actions`` array is a discrete action with ``max + 1``
    choices, anything else a continuous action with the data's range as its bounds. ``names``
    default to ``x0, x1, ...``. A guess: print :meth:`VariableSpec.summary` and check it."""
    x = _float_array("obs", obs, 2)
    a = _float_array("actions", actions)
    labels = list(names) if names is not None else [f"x{i}" for i in range(x.shape[1])]
    if len(labels) != x.shape[1]:
        raise ValueError(f"names has {len(labels)} entries for {x.shape[1]} obs columns")
    variables = []
    for name, column in zip(labels, x.T, strict=True):
        values = np.unique(column)
        integral = bool(np.all(values == np.round(values)))
        k = int(values.max()) + 1 if len(values) else 0
        if integral and values.min() >= 0 and 2 <= k <= MAX_CATEGORIES:
            variables.append(Variable(name, "categorical", k))
        else:
            variables.append(Variable(name, "continuous"))
    if a.ndim == 1 and len(a) and np.all(a == np.round(a)) and a.min() >= 0:
        action = ActionSpec("discrete", max(2, int(a.max()) + 1))
    else:
        flat = a.reshape(len(a), -1)
        low, high = float(flat.min()), float(flat.max())
        if not low < high:
            low, high = low - 1.0, high + 1.0
        action = ActionSpec("continuous", flat.shape[1], low, high)
    return VariableSpec(variables, action)


def _episodes_from(
    n: int, episode_ids: npt.ArrayLike | None, dones: npt.ArrayLike | None
) -> npt.NDArray[np.int64] | None:
    if episode_ids is not None and dones is not None:
        raise ValueError("give episode_ids or dones, not both")
    if episode_ids is not None:
        ids = np.asarray(episode_ids)
        if ids.shape != (n,):
            raise ValueError(f"episode_ids must have shape [{n}], got {ids.shape}")
        if not np.issubdtype(ids.dtype, np.integer):
            as_float = _float_array("episode_ids", ids)
            if not np.all(as_float == np.round(as_float)):
                raise ValueError("episode_ids must be integers")
        ids = ids.astype(np.int64)
        starts = np.r_[0, np.flatnonzero(np.diff(ids)) + 1] if n else np.zeros(0, int)
        if len(np.unique(ids[starts])) != len(starts):
            raise ValueError("episode_ids: the rows of each episode must be consecutive")
        # Renumber 0, 1, 2, ... in order of appearance.
        return np.cumsum(np.r_[0, np.diff(ids) != 0]).astype(np.int64) if n else ids
    if dones is not None:
        ends = np.asarray(dones)
        if ends.shape != (n,):
            raise ValueError(f"dones must have shape [{n}], got {ends.shape}")
        ends = ends.astype(bool)
        return np.r_[0, np.cumsum(ends[:-1])].astype(np.int64) if n else np.zeros(0, np.int64)
    return None


def _check_values(spec: VariableSpec, x: npt.NDArray[np.float64], name: str) -> None:
    for j, v in enumerate(spec.state):
        if v.is_categorical:
            column = x[:, j]
            bad = (column != np.round(column)) | (column < 0) | (column >= v.num_classes)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"{name}[{row}, {j}] = {column[row]:g}: categorical variable {v.name!r} "
                    f"takes the integers 0 .. {v.num_classes - 1}"
                )


def _actions(spec: VariableSpec, actions: Any, n: int) -> npt.NDArray[Any]:
    a = _float_array("actions", actions)
    act = spec.action
    if act.is_discrete:
        if a.shape != (n,):
            raise ValueError(f"actions of a discrete action must have shape [{n}], got {a.shape}")
        bad = (a != np.round(a)) | (a < 0) | (a >= act.n)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"actions[{row}] = {a[row]:g}: the discrete action takes the integers "
                f"0 .. {act.n - 1}"
            )
        return a.astype(np.int64)
    if a.ndim == 1 and act.n == 1:
        a = a[:, None]
    if a.shape != (n, act.n):
        raise ValueError(f"actions must have shape [{n}, {act.n}], got {a.shape}")
    outside = (a < act.low) | (a > act.high)
    if outside.any():
        row, col = (int(i) for i in np.argwhere(outside)[0])
        raise ValueError(
            f"actions[{row}, {col}] = {a[row, col]:g} is outside the action's range "
            f"[{act.low:g}, {act.high:g}] (set the description's action low / high)"
        )
    return a.astype(np.float32)


def from_arrays(
    obs: npt.ArrayLike,
    actions: npt.ArrayLike,
    next_obs: npt.ArrayLike | None = None,
    *,
    episode_ids: npt.ArrayLike | None = None,
    dones: npt.ArrayLike | None = None,
    variables: VariableSpec | Mapping[str, Any] | None = None,
) -> TransitionDataset:
    """A :class:`TransitionDataset` of a user's own transitions (layouts: module docstring).

    ``variables``: a :class:`VariableSpec` or its description
    (:meth:`VariableSpec.from_description`); ``None`` infers one (:func:`infer_variables`).
    Every input is checked: shapes, finite values, categorical values and discrete actions in
    range, continuous actions within the action's bounds, and (transitions layout) that
    ``next_obs[t]`` equals ``obs[t + 1]`` inside each given episode, each with a ``ValueError``
    naming the argument and the first bad row."""
    x = _float_array("obs", obs, 2)
    n, d = x.shape
    if n == 0:
        raise ValueError("obs has no rows")
    if variables is None:
        spec = infer_variables(x if next_obs is None else np.vstack([x, next_obs]), actions)
    elif isinstance(variables, VariableSpec):
        spec = variables
    else:
        spec = VariableSpec.from_description(variables)
    if d != len(spec):
        raise ValueError(f"obs has {d} columns, variables describe {len(spec)}")
    _check_values(spec, x, "obs")
    a = _actions(spec, actions, n)
    episodes = _episodes_from(n, episode_ids, dones)
    if next_obs is None:  # trajectories: row t + 1 is the successor of row t
        if episodes is None:
            episodes = np.zeros(n, dtype=np.int64)
        keep = np.flatnonzero(episodes[:-1] == episodes[1:])
        if len(keep) == 0:
            raise ValueError("no episode has two steps: nothing to learn from (trajectories)")
        x32 = x.astype(np.float32)
        return TransitionDataset(
            spec, x32[keep], a[keep], x32[keep + 1], episodes[keep], env="data", env_kwargs={}
        )
    y = _float_array("next_obs", next_obs, 2)
    if y.shape != x.shape:
        raise ValueError(f"next_obs must have the shape of obs {x.shape}, got {y.shape}")
    _check_values(spec, y, "next_obs")
    continues = np.all(np.isclose(x[1:], y[:-1], rtol=1e-6, atol=1e-6), axis=1)
    if episodes is None:
        episodes = np.r_[0, np.cumsum(~continues)].astype(np.int64)
    else:
        broken = np.flatnonzero((episodes[1:] == episodes[:-1]) & ~continues)
        if len(broken):
            t = int(broken[0])
            raise ValueError(
                f"next_obs[{t}] is not obs[{t + 1}] although rows {t} and {t + 1} are one "
                "episode: the rows of an episode must be consecutive steps (or give no "
                "episode ids and let episodes break there)"
            )
    return TransitionDataset(
        spec, x.astype(np.float32), a, y.astype(np.float32), episodes, env="data", env_kwargs={}
    )


def _field(episode: Any, key: str, k: int) -> Any:
    found = episode.get(key) if isinstance(episode, Mapping) else getattr(episode, key, None)
    if found is None:
        raise ValueError(f"episode {k} has no {key!r}")
    return found


def from_episodes(
    episodes: Iterable[Any], variables: VariableSpec | Mapping[str, Any] | None = None
) -> TransitionDataset:
    """A dataset from episodes that each have ``observations [T + 1, d]`` and ``actions [T]``
    (or ``[T, n]``), as attributes or keys: Minari's ``EpisodeData``
    (``minari.load_dataset(name).iterate_episodes()``) and plain dicts alike."""
    obs, acts, ids = [], [], []
    for k, episode in enumerate(episodes):
        o = _float_array(f"episode {k} observations", _field(episode, "observations", k))
        a = np.asarray(_field(episode, "actions", k))
        if o.ndim != 2 or len(o) != len(a) + 1:
            raise ValueError(
                f"episode {k}: observations must be [T + 1, d] for T actions, got "
                f"{o.shape} and {a.shape}"
            )
        obs.append(o)
        # The final observation has no action: pad with the last one (never used).
        acts.append(np.concatenate([a, a[-1:]]) if len(a) else a)
        ids.append(np.full(len(o), k, dtype=np.int64))
    if not obs:
        raise ValueError("episodes is empty")
    return from_arrays(
        np.concatenate(obs),
        np.concatenate(acts),
        episode_ids=np.concatenate(ids),
        variables=variables,
    )


# ---------------------------------------------------------------------- files
def _read_table(path: Path) -> dict[str, npt.NDArray[Any]]:
    """``{column: values}`` of a CSV (numpy) or Parquet / Feather / Arrow (pyarrow) file."""
    if path.suffix == ".csv":
        with path.open() as f:
            header = f.readline().strip()
        names = [c.strip().strip('"') for c in header.split(",")]
        try:
            values = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{path}: not a numeric CSV table with a header line ({exc})") from exc
        if values.shape[1] != len(names):
            raise ValueError(f"{path}: {len(names)} header names for {values.shape[1]} columns")
        return {name: values[:, i] for i, name in enumerate(names)}
    try:
        import pyarrow.feather as feather
        import pyarrow.parquet as parquet
    except ImportError:
        raise ValueError(
            f"{path}: reading {path.suffix} files needs pyarrow (pip install pyarrow, or "
            "the data extra: pip install 'causal-dynamics-learning[data]')"
        ) from None
    try:
        table = parquet.read_table(path) if path.suffix == ".parquet" else feather.read_table(path)
    except Exception as exc:  # ArrowInvalid, OSError
        raise ValueError(f"{path}: not readable as {path.suffix[1:]} ({exc})") from exc
    return {name: table.column(name).to_numpy() for name in table.column_names}


def _from_table(
    path: Path,
    columns: dict[str, npt.NDArray[Any]],
    description: Mapping[str, Any] | None,
    action_columns: Sequence[str] | None = None,
) -> TransitionDataset:
    episode_col = str((description or {}).get("episode", "episode"))
    done_col = str((description or {}).get("done", "done"))
    action_desc = (description or {}).get("action", {})
    action_cols = action_desc.get("columns") if isinstance(action_desc, Mapping) else None
    if action_cols is not None and action_columns is not None:
        raise ValueError("action_columns: the description names the action columns already")
    if action_cols is None and action_columns is not None:
        action_cols = list(action_columns)
    if action_cols is None:
        action_cols = (
            ["action"]
            if "action" in columns
            else sorted(
                (c for c in columns if c.startswith("action_")), key=lambda c: int(c[7:] or 0)
            )
        )
    if not action_cols:
        raise ValueError(
            f"{path}: no action column (name it 'action', or 'action_0', 'action_1', ...; or "
            'list them in the description as "action": {"columns": [...]})'
        )
    missing = [c for c in action_cols if c not in columns]
    if missing:
        raise ValueError(f"{path}: no column(s) {missing} (columns: {sorted(columns)})")
    reserved = {*action_cols, episode_col, done_col}
    if description is not None:
        spec = VariableSpec.from_description(description)
        names = list(spec.names)
        missing = [c for c in names if c not in columns]
        if missing:
            raise ValueError(
                f"{path}: no column(s) {missing} for the described variables "
                f"(columns: {sorted(columns)})"
            )
    else:
        names = [c for c in columns if c not in reserved and not c.startswith("next_")]
        spec = None
    obs = np.stack([np.asarray(columns[c], dtype=np.float64) for c in names], axis=1)
    actions = np.stack([np.asarray(columns[c], dtype=np.float64) for c in action_cols], axis=1)
    next_names = [f"next_{c}" for c in names]
    next_obs = None
    if all(c in columns for c in next_names):
        next_obs = np.stack([np.asarray(columns[c], dtype=np.float64) for c in next_names], axis=1)
    if spec is None:
        spec = infer_variables(obs, actions[:, 0] if actions.shape[1] == 1 else actions, names)
    if spec.action.is_discrete or actions.shape[1] == 1:
        actions = actions[:, 0] if spec.action.is_discrete else actions
    try:
        return from_arrays(
            obs,
            actions,
            next_obs,
            episode_ids=columns.get(episode_col),
            dones=columns.get(done_col) if episode_col not in columns else None,
            variables=spec,
        )
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def read_transitions(
    path: str | os.PathLike[str],
    variables: VariableSpec | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    *,
    action_columns: Sequence[str] | None = None,
) -> TransitionDataset:
    """Read a user's transitions from ``path`` (formats: the module docstring).

    ``variables``: a :class:`VariableSpec`, its description, or the path of a description's
    JSON file; ``None`` takes the variables a dataset directory stores, or infers them for an
    array or table file (:func:`infer_variables`). A dataset directory whose stored variables
    differ from the given ones is refused. ``action_columns``: the table columns of the action
    where the description does not name them."""
    where = Path(path)
    description: Mapping[str, Any] | None = None
    spec: VariableSpec | None = None
    if isinstance(variables, VariableSpec):
        spec = variables
        description = spec.to_dict()
    elif isinstance(variables, Mapping):
        description = variables
        spec = VariableSpec.from_description(variables)
    elif variables is not None:
        description = read_description(variables)
        try:
            spec = VariableSpec.from_description(description)
        except ValueError as exc:
            raise ValueError(f"{Path(variables)}: {exc}") from exc
    if where.is_dir():
        dataset = TransitionDataset.load(where)
        if spec is not None and dataset.spec != spec:
            raise ValueError(
                f"{where} stores other variables than variables= describes:\n"
                f"{dataset.spec.summary()}"
            )
        return dataset
    if not where.exists():
        raise ValueError(f"data={str(path)!r}: no such file or directory")
    if where.suffix == ".npz":
        return _from_npz(where, spec)
    if where.suffix in TABLE_SUFFIXES:
        return _from_table(where, _read_table(where), description, action_columns)
    raise ValueError(
        f"data={str(path)!r}: unknown format {where.suffix!r} (a dataset directory, .npz, "
        f"{', '.join(TABLE_SUFFIXES)})"
    )


def _from_npz(path: Path, spec: VariableSpec | None) -> TransitionDataset:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as exc:  # BadZipFile, OSError, ValueError (object arrays)
        raise ValueError(f"{path}: not a readable .npz file ({exc})") from exc

    def pick(*names: str) -> npt.NDArray[Any] | None:
        return next((arrays[k] for k in names if k in arrays), None)

    obs, actions = pick("obs", "observations"), pick("action", "actions")
    if obs is None or actions is None:
        raise ValueError(f"{path}: needs arrays 'obs' and 'action' (has {sorted(arrays)})")
    try:
        return from_arrays(
            obs,
            actions,
            pick("next_obs", "next_observations"),
            episode_ids=pick("episode", "episode_ids"),
            dones=pick("done", "dones", "terminals"),
            variables=spec,
        )
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
