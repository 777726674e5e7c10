"""cdl.graph against the paper's Fig. 2 example and an independent pure-Python reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdl import graph


def reference_partition(g: np.ndarray) -> tuple[set[int], set[int], set[int]]:
    """Obviously-correct reference: explicit unrolling over d + 1 time steps.

    Node (t, i) is s_i at time t. A path of any length in the unrolled graph visits at most d
    distinct variables before repeating, so d + 1 steps suffice to find every reachable variable.
    """
    d = g.shape[0]
    horizon = d + 1
    # Descendants of the action taken at time 0 (any later action has the same descendants).
    frontier = {j for j in range(d) if g[j, d]}
    controllable = set(frontier)
    for _ in range(horizon):
        frontier = {j for j in range(d) for i in frontier if g[j, i]}
        controllable |= frontier
    # Ancestors of controllable variables: walk edges backwards in time.
    ancestors: set[int] = set()
    frontier = set(controllable)
    for _ in range(horizon):
        frontier = {i for i in range(d) for j in frontier if g[j, i]}
        ancestors |= frontier
    relevant = ancestors - controllable
    irrelevant = set(range(d)) - controllable - relevant
    return controllable, relevant, irrelevant


def reference_influence(g: np.ndarray, steps: int) -> np.ndarray:
    """out[k-1, j, i]: s_i(0) (or a(0)) reaches s_j(k), by enumerating k-step walks."""
    d = g.shape[0]
    out = np.zeros((steps, d, d + 1), dtype=bool)
    for source in range(d + 1):
        frontier = {j for j in range(d) if g[j, source]}
        for k in range(steps):
            for j in frontier:
                out[k, j, source] = True
            frontier = {j for j in range(d) for i in frontier if g[j, i]}
    return out


def random_graphs(max_d: int = 64) -> st.SearchStrategy[np.ndarray]:
    @st.composite
    def build(draw: st.DrawFn) -> np.ndarray:
        d = draw(st.integers(1, max_d))
        density = draw(st.sampled_from([0.0, 0.01, 0.03, 0.1, 0.3]))
        seed = draw(st.integers(0, 2**32 - 1))
        rng = np.random.default_rng(seed)
        return rng.random((d, d + 1)) < density

    return build()


def test_paper_example_partition() -> None:
    g, names = graph.paper_example()
    p = graph.partition(g)
    assert p.controllable.tolist() == [0, 1]
    assert p.action_relevant.tolist() == [2, 3]
    assert p.action_irrelevant.tolist() == [4]
    assert p.labels == (
        "controllable",
        "controllable",
        "action_relevant",
        "action_relevant",
        "action_irrelevant",
    )
    assert p.controllable.dtype == np.int64
    assert "s3, s4" in p.describe(names)


def test_paper_example_dashed_edge_is_optional() -> None:
    g, _ = graph.paper_example()
    g[4, 3] = False  # the dashed s4 -> s5 of Fig. 2
    assert graph.partition(g).action_irrelevant.tolist() == [4]


def test_paper_example_abstraction_and_influence() -> None:
    g, _ = graph.paper_example()
    a = graph.abstraction(g)
    assert a.kept.tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(a.graph, g[np.ix_([0, 1, 2, 3], [0, 1, 2, 3, 5])])
    inf = graph.influence(g, 2)
    assert inf.shape == (2, 5, 6)
    assert not inf[0, 1, 3] and inf[1, 1, 3]  # s4(t) -> s3(t+1) -> s2(t+2)


@settings(max_examples=150, deadline=None)
@given(random_graphs())
def test_partition_matches_reference(g: np.ndarray) -> None:
    c, r, i = reference_partition(g)
    p = graph.partition(g)
    assert set(p.controllable.tolist()) == c
    assert set(p.action_relevant.tolist()) == r
    assert set(p.action_irrelevant.tolist()) == i
    for arr in (p.controllable, p.action_relevant, p.action_irrelevant):
        assert np.all(np.diff(arr) > 0)


@settings(max_examples=100, deadline=None)
@given(random_graphs(max_d=24), st.integers(1, 5))
def test_influence_matches_reference(g: np.ndarray, steps: int) -> None:
    np.testing.assert_array_equal(graph.influence(g, steps), reference_influence(g, steps))


@settings(max_examples=100, deadline=None)
@given(random_graphs())
def test_abstraction_keeps_controllable_and_relevant(g: np.ndarray) -> None:
    c, r, _ = reference_partition(g)
    a = graph.abstraction(g)
    kept = sorted(c | r)
    assert a.kept.tolist() == kept
    np.testing.assert_array_equal(a.graph, g[np.ix_(kept, [*kept, g.shape[0]])])


def test_scores_with_threshold() -> None:
    g, _ = graph.paper_example()
    scores = np.where(g, 0.5, 0.01).astype(np.float32)
    np.testing.assert_array_equal(graph.as_graph(scores, threshold=0.02), g)
    p = graph.partition(scores, threshold=0.02)
    assert p.controllable.tolist() == [0, 1]
    # The threshold is inclusive: CMI >= epsilon is an edge.
    assert graph.as_graph(np.array([[0.02, 0.0]]), threshold=0.02).tolist() == [[True, False]]


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.zeros(4, dtype=bool), r"2-D .* got shape \(4,\)"),
        (np.zeros((3, 3), dtype=bool), r"got shape \(3, 3\)"),
        (np.zeros((0, 1), dtype=bool), r"got shape \(0, 1\)"),
        (np.zeros((2, 3, 1), dtype=bool), r"got shape \(2, 3, 1\)"),
    ],
)
def test_bad_shapes_raise_value_error(bad: np.ndarray, match: str) -> None:
    for fn in (graph.partition, graph.abstraction, lambda g: graph.influence(g, 2)):
        with pytest.raises(ValueError, match=match):
            fn(bad)


def test_bad_scores_raise_value_error() -> None:
    scores = np.full((2, 3), 0.5)
    with pytest.raises(ValueError, match=r"threshold="):
        graph.partition(scores)
    scores[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"NaN at \[1, 2\]"):
        graph.partition(scores, threshold=0.1)
    with pytest.raises(ValueError, match="NaN"):
        graph.partition(np.full((2, 3), 0.5), threshold=float("nan"))
    with pytest.raises(TypeError, match="dtype"):
        graph.partition(np.array([["a", "b"]]))
    with pytest.raises(ValueError, match="steps"):
        graph.influence(np.zeros((1, 2), dtype=bool), 0)
    with pytest.raises(TypeError, match="steps"):
        graph.influence(np.zeros((1, 2), dtype=bool), 1.5)  # type: ignore[arg-type]


def test_core_rejects_bad_input_without_panicking() -> None:
    """Inputs that would index out of bounds in a naive engine come back as ValueError."""
    from cdl import _core

    with pytest.raises(ValueError, match=r"shape \(3, 2\)"):
        _core.graph_partition(np.zeros((3, 2), dtype=bool))
    with pytest.raises(ValueError, match=r"shape \(0, 1\)"):
        _core.graph_influence(np.zeros((0, 1), dtype=bool), 3)
    with pytest.raises(ValueError, match="NaN"):
        _core.graph_from_scores(np.array([[np.nan, 1.0]]), 0.5)
    # Non-contiguous views are accepted and read correctly.
    g, _ = graph.paper_example()
    wide = np.zeros((5, 12), dtype=bool)
    wide[:, ::2] = g
    c, _, _ = _core.graph_partition(wide[:, ::2])
    assert c.tolist() == [0, 1]


def test_large_graph_runs() -> None:
    rng = np.random.default_rng(0)
    g = rng.random((1000, 1001)) < 0.05
    p = graph.partition(g)
    assert len(p.controllable) + len(p.action_relevant) + len(p.action_irrelevant) == 1000


@st.composite
def scores_and_groups(draw: st.DrawFn) -> tuple[np.ndarray, list[list[int]]]:
    d = draw(st.integers(1, 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    labels = rng.integers(0, draw(st.integers(1, d)), size=d)
    groups = [np.flatnonzero(labels == k).tolist() for k in np.unique(labels)]
    return rng.random((d, d + 1)), [groups[i] for i in rng.permutation(len(groups))]


@settings(max_examples=100, deadline=None)
@given(scores_and_groups(), st.floats(0.0, 1.0))
def test_object_graph_matches_a_reference_and_commutes_with_thresholding(
    case: tuple[np.ndarray, list[list[int]]], threshold: float
) -> None:
    scores, groups = case
    d, k = scores.shape[0], len(groups)
    edges = scores >= threshold
    reference = np.zeros((k, k + 1), dtype=bool)
    for row, effects in enumerate(groups):
        for j in effects:
            for col, causes in enumerate(groups):
                reference[row, col] |= any(edges[j, i] for i in causes)
            reference[row, k] |= bool(edges[j, d])
    np.testing.assert_array_equal(graph.object_graph(edges, groups), reference)
    np.testing.assert_array_equal(graph.object_graph(scores, groups) >= threshold, reference)


def test_object_groups_of_the_manipulation_scene() -> None:
    from cdl.envs.manipulation.layout import OBJECT_NAMES, object_slices, variables

    groups = graph.object_groups(variables().names)
    assert tuple(groups) == OBJECT_NAMES
    assert groups == {n: list(range(s.start, s.stop)) for n, s in object_slices().items()}
    assert graph.object_groups(["a", "b_x", "b_y", "c_d_e"]) == {
        "a": [0],
        "b": [1, 2],
        "c_d": [3],
    }


def test_object_graph_rejects_bad_groups() -> None:
    g = np.zeros((3, 4), dtype=bool)
    with pytest.raises(ValueError, match=r"missing \[2\], repeated or out of range \[1\]"):
        graph.object_graph(g, [[0, 1], [1]])
    with pytest.raises(ValueError, match=r"out of range \[5\]"):
        graph.object_graph(g, [[0, 1, 2, 5]])
    with pytest.raises(ValueError, match="at least one variable"):
        graph.object_graph(g, [[0, 1, 2], []])
    with pytest.raises(ValueError, match="names\\[1\\]"):
        graph.object_groups(["a", ""])
