"""Causal-graph analysis: the paper's state partition and abstraction (Sec. 3.2).

Convention (used by the whole project): a causal dynamics graph over ``d`` state variables and
the action is a matrix ``G`` of shape ``(d, d + 1)``. ``G[j, i]`` means ``s_i(t) -> s_j(t+1)`` for
``i < d`` and ``G[j, d]`` means ``a(t) -> s_j(t+1)``: row = effect, column = cause, last column =
the action. Every function accepts a boolean matrix, or a float score matrix (for example CMI
values) together with ``threshold=``, in which case an edge is ``score >= threshold``.

The one-step graph repeats at every time step. Ancestors and descendants are taken over this
time-unrolled graph (Definitions 1-3):

* controllable ``C``: descendants of the action;
* action-relevant ``R``: ancestors of controllable variables that are not controllable;
* action-irrelevant ``I``: the rest.

The abstraction keeps ``phi(s) = (s^C, s^R)``. The algorithms run in Rust (``cdl-graph``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cdl import _core
from cdl._io import check_allocation

__all__ = [
    "Abstraction",
    "Partition",
    "abstraction",
    "as_graph",
    "format_graph",
    "influence",
    "object_graph",
    "object_groups",
    "paper_example",
    "partition",
]

MAX_INFLUENCE_ENTRIES = 2**31
"""Largest output of :func:`influence` (``steps * d * (d + 1)`` booleans)."""

CONTROLLABLE = "controllable"
ACTION_RELEVANT = "action_relevant"
ACTION_IRRELEVANT = "action_irrelevant"


def as_graph(graph: npt.ArrayLike, threshold: float | None = None) -> npt.NDArray[np.bool_]:
    """Return ``graph`` as a boolean ``(d, d + 1)`` matrix.

    Boolean input is checked and returned; numeric input needs ``threshold`` and becomes
    ``graph >= threshold``. Raises ``ValueError`` for a wrong shape, NaN scores or a missing
    threshold, and ``TypeError`` for non-numeric input.
    """
    array = np.asarray(graph)
    if array.ndim != 2:
        raise ValueError(f"graph must be a 2-D (d, d + 1) matrix, got shape {array.shape}")
    rows, cols = array.shape
    if rows < 1 or cols != rows + 1:
        raise ValueError(f"graph must have shape (d, d + 1) with d >= 1, got shape {array.shape}")
    if array.dtype == np.bool_:
        if threshold is not None:
            raise ValueError("threshold= only applies to float score matrices, got a boolean graph")
        return np.ascontiguousarray(array)
    if not (np.issubdtype(array.dtype, np.number)) or np.iscomplexobj(array):
        raise TypeError(f"graph must be boolean or real numeric, got dtype {array.dtype}")
    if threshold is None:
        raise ValueError(
            f"a numeric score matrix of shape {array.shape} needs threshold= "
            "(edges are scores >= threshold); pass a boolean matrix otherwise"
        )
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float, np.number)):
        raise TypeError(f"threshold must be a number, got {type(threshold).__name__}")
    if not np.isfinite(threshold):
        raise ValueError(f"threshold must be a finite number, not NaN or infinite: {threshold}")
    return _core.graph_from_scores(np.ascontiguousarray(array, dtype=np.float64), float(threshold))


@dataclass(frozen=True)
class Partition:
    """The split of the state variables into the paper's three kinds (sorted int64 indices)."""

    controllable: npt.NDArray[np.int64]
    action_relevant: npt.NDArray[np.int64]
    action_irrelevant: npt.NDArray[np.int64]
    labels: tuple[str, ...]
    """One of ``"controllable"``, ``"action_relevant"``, ``"action_irrelevant"`` per variable."""

    def to_dict(self) -> dict[str, list[int]]:
        return {
            CONTROLLABLE: self.controllable.tolist(),
            ACTION_RELEVANT: self.action_relevant.tolist(),
            ACTION_IRRELEVANT: self.action_irrelevant.tolist(),
        }

    def describe(self, names: Sequence[str] | None = None) -> str:
        """A human-readable summary, using variable ``names`` when given."""
        names = list(names) if names is not None else [f"s{i}" for i in range(len(self.labels))]
        if len(names) != len(self.labels):
            raise ValueError(f"expected {len(self.labels)} names, got {len(names)}")
        lines = []
        for title, index in (
            ("controllable", self.controllable),
            ("action-relevant", self.action_relevant),
            ("action-irrelevant", self.action_irrelevant),
        ):
            members = ", ".join(names[i] for i in index) or "-"
            lines.append(f"{title:>17}: {members}")
        return "\n".join(lines)


@dataclass(frozen=True)
class Abstraction:
    """The kept variables ``C + R`` (ascending) and the graph restricted to them."""

    kept: npt.NDArray[np.int64]
    graph: npt.NDArray[np.bool_]
    """Shape ``(k, k + 1)``; the last column is the action."""


def partition(graph: npt.ArrayLike, threshold: float | None = None) -> Partition:
    """Split the state variables into controllable / action-relevant / action-irrelevant."""
    g = as_graph(graph, threshold)
    controllable, relevant, irrelevant = _core.graph_partition(g)
    labels = [ACTION_IRRELEVANT] * g.shape[0]
    for i in controllable:
        labels[i] = CONTROLLABLE
    for i in relevant:
        labels[i] = ACTION_RELEVANT
    return Partition(controllable, relevant, irrelevant, tuple(labels))


def abstraction(graph: npt.ArrayLike, threshold: float | None = None) -> Abstraction:
    """The state abstraction ``phi(s) = (s^C, s^R)`` and its causal graph."""
    kept, sub = _core.graph_abstraction(as_graph(graph, threshold))
    return Abstraction(kept, sub)


def influence(
    graph: npt.ArrayLike, steps: int, threshold: float | None = None
) -> npt.NDArray[np.bool_]:
    """Multi-step influence, shape ``(steps, d, d + 1)``.

    ``steps * d * (d + 1)`` may be at most :data:`MAX_INFLUENCE_ENTRIES` (and must fit in
    memory): larger sizes are refused before anything is allocated.
    ``out[k - 1, j, i]`` says that ``s_i(t)`` (``a(t)`` for ``i == d``) can affect
    ``s_j(t + k)``: the unrolled graph has a path of exactly ``k`` steps. Self-loops are used as
    given; set the diagonal first to apply Assumption A3 (then "exactly k" means "within k").
    """
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)):
        raise TypeError(f"steps must be an int, got {type(steps).__name__}")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    g = as_graph(graph, threshold)
    d = g.shape[0]
    # The output and the engine's working copy: two bytes per entry.
    check_allocation(
        "steps",
        int(steps),
        2 * int(steps) * d * (d + 1),
        f"{steps:,} x {d} x {d + 1} influence entries",
        MAX_INFLUENCE_ENTRIES // (d * (d + 1)),
    )
    return _core.graph_influence(g, int(steps))


def object_groups(names: Sequence[str]) -> dict[str, list[int]]:
    """The state variables grouped into objects by name: ``eef_x``, ``eef_y``, ``eef_z`` form
    ``eef``. An object is the part of a name before its last ``_``; a name without one is an
    object of its own. Groups keep the order in which their first variables appear."""
    groups: dict[str, list[int]] = {}
    for index, name in enumerate(names):
        if not isinstance(name, str) or not name:
            raise ValueError(f"names[{index}] must be a non-empty string, got {name!r}")
        groups.setdefault(name.rpartition("_")[0] or name, []).append(index)
    return groups


def object_graph(
    graph: npt.ArrayLike, groups: Mapping[str, Sequence[int]] | Sequence[Sequence[int]]
) -> npt.NDArray[np.float64] | npt.NDArray[np.bool_]:
    """The graph between objects: shape ``(k, k + 1)`` for ``k`` groups of state variables,
    the last column the action, like the variable-level convention.

    An object ``B`` depends on ``A`` when any variable of ``B`` depends on any variable of ``A``:
    a boolean graph takes ``any`` over the block, a score matrix the ``max`` (so thresholding the
    object-level scores gives the object-level graph of the thresholded scores). ``groups``
    (e.g. from :func:`object_groups`) must cover every state variable exactly once."""
    array = np.asarray(graph)
    if array.dtype == np.bool_:
        g = as_graph(array)
    else:
        as_graph(array, threshold=0.0)  # the shape, dtype and NaN checks
        g = array.astype(np.float64)
    d = g.shape[0]
    members = [list(v) for v in (groups.values() if isinstance(groups, Mapping) else groups)]
    if any(not m for m in members):
        raise ValueError("groups: every group needs at least one variable")
    counts = Counter(int(i) for m in members for i in m)
    missing = sorted(set(range(d)) - set(counts))
    extra = sorted(i for i, n in counts.items() if n > 1 or not 0 <= i < d)
    if missing or extra:
        raise ValueError(
            f"groups must hold each of the {d} state variables exactly once: "
            f"missing {missing}, repeated or out of range {extra}"
        )
    k = len(members)
    out = np.zeros((k, k + 1), dtype=g.dtype)
    for row, effects in enumerate(members):
        block = g[effects]
        for col, causes in enumerate(members):
            out[row, col] = block[:, causes].max()
        out[row, k] = block[:, d].max()
    return out


def paper_example() -> tuple[npt.NDArray[np.bool_], tuple[str, ...]]:
    """The causal dynamics model of the paper's Fig. 2 and its variable names.

    Five state variables with self-loops; ``a -> s1``, ``s1 -> s2``, ``s3 -> s2``, ``s4 -> s3``
    and the dashed ``s4 -> s5``. So ``s1, s2`` are controllable, ``s3, s4`` action-relevant (``s4``
    reaches ``s2`` through ``s4(t) -> s3(t+1) -> s2(t+2)``) and ``s5`` action-irrelevant.
    """
    d = 5
    g = np.eye(d, d + 1, dtype=bool)
    for effect, cause in [(0, d), (1, 0), (1, 2), (2, 3), (4, 3)]:
        g[effect, cause] = True
    return g, ("s1", "s2", "s3", "s4", "s5")


def format_graph(graph: npt.ArrayLike, names: Sequence[str]) -> str:
    """A text table of a boolean ``(d, d + 1)`` graph: one row per effect, one column per cause
    (the last is the action ``a``), ``x`` for an edge and ``.`` for none."""
    g = np.asarray(graph)
    columns = [*names, "a"]
    width = max(len(n) for n in columns) + 1
    header = " " * width + "".join(f"{c:>{width}}" for c in columns)
    rows = [
        f"{names[j]:>{width}}" + "".join(f"{'x' if e else '.':>{width}}" for e in g[j])
        for j in range(g.shape[0])
    ]
    return "\n".join([header, *rows])
