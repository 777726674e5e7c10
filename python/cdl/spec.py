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

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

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
