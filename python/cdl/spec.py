"""Variable metadata shared by every environment and model.

An environment describes its state variables and its action with a :class:`VariableSpec`
(``env.variables``). Models build their input encoders and output heads from it, so the chemical,
physical and manipulation environments need no special code in the learners.

* A ``categorical`` state variable takes integer values ``0 .. num_classes - 1`` (stored as floats
  in observations); models feed it one-hot and predict it with a Categorical head.
* A ``continuous`` state variable is one real number; models predict it with a Normal head.
* A ``discrete`` action is one integer in ``0 .. n - 1`` (fed one-hot); a ``continuous`` action is
  a vector of ``n`` reals in ``[low, high]``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

VariableKind = Literal["categorical", "continuous"]
ActionKind = Literal["discrete", "continuous"]


@dataclass(frozen=True)
class Variable:
    """One state variable: its name, kind and (for categorical ones) number of classes."""

    name: str
    kind: VariableKind
    num_classes: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("categorical", "continuous"):
            raise ValueError(f"kind must be 'categorical' or 'continuous', got {self.kind!r}")
        if self.kind == "categorical" and self.num_classes < 2:
            raise ValueError(
                f"categorical variable {self.name!r} needs num_classes >= 2, got {self.num_classes}"
            )
        if self.kind == "continuous" and self.num_classes != 0:
            raise ValueError(f"continuous variable {self.name!r} must have num_classes == 0")

    @property
    def is_categorical(self) -> bool:
        return self.kind == "categorical"

    @property
    def input_size(self) -> int:
        """Width of the variable's encoding as a model input (one-hot size or 1)."""
        return self.num_classes if self.is_categorical else 1


@dataclass(frozen=True)
class ActionSpec:
    """The action: ``n`` discrete choices, or an ``n``-dimensional continuous vector."""

    kind: ActionKind
    n: int
    low: float = -1.0
    high: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in ("discrete", "continuous"):
            raise ValueError(f"action kind must be 'discrete' or 'continuous', got {self.kind!r}")
        if self.n < 1:
            raise ValueError(f"action size n must be >= 1, got {self.n}")

    @property
    def is_discrete(self) -> bool:
        return self.kind == "discrete"

    @property
    def input_size(self) -> int:
        """Width of the action's encoding as a model input (one-hot size or dimension)."""
        return self.n

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """``count`` actions drawn uniformly from ``rng``: ``[count]`` int64 choices in
        ``[0, n)`` (discrete), or ``[count, n]`` float32 values in ``[low, high]``."""
        if self.is_discrete:
            return rng.integers(0, self.n, size=count, dtype=np.int64)
        return rng.uniform(self.low, self.high, size=(count, self.n)).astype(np.float32)


@dataclass(frozen=True)
class VariableSpec:
    """State variables (in observation order) and the action of an environment."""

    state: tuple[Variable, ...]
    action: ActionSpec

    def __init__(self, state: Sequence[Variable], action: ActionSpec) -> None:
        object.__setattr__(self, "state", tuple(state))
        object.__setattr__(self, "action", action)
        if not self.state:
            raise ValueError("a VariableSpec needs at least one state variable")

    def __len__(self) -> int:
        return len(self.state)

    def __iter__(self) -> Iterator[Variable]:
        return iter(self.state)

    def __getitem__(self, index: int) -> Variable:
        return self.state[index]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.state)

    @property
    def graph_column_names(self) -> tuple[str, ...]:
        """Names of the ``d + 1`` causes of a ``(d, d + 1)`` graph: the variables, then action."""
        return (*self.names, "action")

    def to_dict(self) -> dict[str, object]:
        """A JSON-ready description (used in checkpoints and ``result.json``)."""
        return {
            "state": [
                {"name": v.name, "kind": v.kind, "num_classes": v.num_classes} for v in self.state
            ],
            "action": {
                "kind": self.action.kind,
                "n": self.action.n,
                "low": self.action.low,
                "high": self.action.high,
            },
        }

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> VariableSpec:
        state = [Variable(**v) for v in data["state"]]  # type: ignore[attr-defined]
        return cls(state, ActionSpec(**data["action"]))  # type: ignore[arg-type]

    @classmethod
    def from_description(cls, description: Mapping[str, Any]) -> VariableSpec:
        """A spec from a short description (the JSON of ``cdl train --variables``)::

            {"state": ["angle", "velocity", {"name": "mode", "kind": "categorical",
                                             "num_classes": 3}],
             "action": {"kind": "continuous", "n": 1, "low": -2.0, "high": 2.0}}

        A state entry is a name (a continuous variable) or a :class:`Variable`'s fields
        (``kind`` defaults to ``"continuous"``, or ``"categorical"`` when ``num_classes`` is
        given). The action is :class:`ActionSpec`'s fields; a ``"columns"`` entry (the table
        columns that hold the action, read by :func:`cdl.data.read_transitions`) is allowed and
        ignored here. :meth:`to_dict`'s output is a description too. ``ValueError`` naming the
        entry for anything else."""
        if not isinstance(description, Mapping):
            raise ValueError(
                f"variables must be a JSON object with 'state' and 'action', "
                f"got {type(description).__name__}"
            )
        unknown = sorted(set(description) - {"state", "action", "episode", "done"})
        if unknown:
            raise ValueError(f"variables: unknown key(s) {unknown} (known: state, action)")
        state = description.get("state")
        if not isinstance(state, Sequence) or isinstance(state, str) or not state:
            raise ValueError("variables.state must be a non-empty list of names or objects")
        variables = []
        for i, entry in enumerate(state):
            where = f"variables.state[{i}]"
            if isinstance(entry, str):
                variables.append(Variable(entry, "continuous"))
                continue
            if not isinstance(entry, Mapping) or not isinstance(entry.get("name"), str):
                raise ValueError(
                    f"{where} must be a name or an object with a 'name', got {entry!r}"
                )
            extra = sorted(set(entry) - {"name", "kind", "num_classes"})
            if extra:
                raise ValueError(f"{where}: unknown key(s) {extra}")
            classes = entry.get("num_classes", 0)
            kind = entry.get("kind", "categorical" if classes else "continuous")
            if isinstance(classes, bool) or not isinstance(classes, int):
                raise ValueError(f"{where}.num_classes must be an int, got {classes!r}")
            try:
                variables.append(Variable(entry["name"], kind, classes))
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from exc
        names = [v.name for v in variables]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"variables.state: duplicate name(s) {dup}")
        action = description.get("action")
        if not isinstance(action, Mapping):
            raise ValueError(
                "variables.action must be an object such as "
                '{"kind": "discrete", "n": 4} or {"kind": "continuous", "n": 2}'
            )
        fields = {k: v for k, v in action.items() if k != "columns"}
        extra = sorted(set(fields) - {"kind", "n", "low", "high"})
        if extra:
            raise ValueError(f"variables.action: unknown key(s) {extra}")
        n = fields.get("n")
        if isinstance(n, bool) or not isinstance(n, int):
            raise ValueError(f"variables.action.n must be an int, got {n!r}")
        for bound in ("low", "high"):
            value = fields.get(bound, 0.0)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"variables.action.{bound} must be a number, got {value!r}")
        try:
            spec_action = ActionSpec(**fields)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"variables.action: {exc}") from exc
        if not spec_action.is_discrete and not spec_action.low < spec_action.high:
            raise ValueError(
                f"variables.action: low must be < high, got [{spec_action.low}, {spec_action.high}]"
            )
        return cls(variables, spec_action)

    def summary(self) -> str:
        """A few lines describing the variables and the action (what ``cdl data inspect``
        prints for a user to check)."""
        lines = [f"{len(self)} state variables:"]
        for i, v in enumerate(self.state):
            kind = f"categorical, {v.num_classes} classes" if v.is_categorical else "continuous"
            lines.append(f"  {i:>3}  {v.name:<20} {kind}")
        a = self.action
        if a.is_discrete:
            lines.append(f"action: discrete, {a.n} choices")
        else:
            lines.append(f"action: continuous, {a.n}-dimensional in [{a.low:g}, {a.high:g}]")
        return "\n".join(lines)


def load_variables(source: str | os.PathLike[str] | Mapping[str, Any]) -> VariableSpec:
    """A :class:`VariableSpec` from a description: a dict, or the path of its JSON file (see
    :meth:`VariableSpec.from_description`); ``ValueError`` naming the file or entry."""
    if isinstance(source, Mapping):
        return VariableSpec.from_description(source)
    try:
        return VariableSpec.from_description(read_description(source))
    except ValueError as exc:
        if str(exc).startswith("variables="):
            raise
        raise ValueError(f"{Path(source)}: {exc}") from exc


def read_description(path: str | os.PathLike[str]) -> Any:
    """The JSON in the variables description file ``path``; ``ValueError`` naming it when it is
    missing or not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"variables={str(path)!r}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"variables={str(path)!r}: not readable as JSON ({exc})") from exc
