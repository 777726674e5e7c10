"""``cdl bench graph``: the causal-graph partition in Rust against a pure-Python BFS."""

from __future__ import annotations

import argparse
from functools import partial

import numpy as np

from cdl.bench.timing import best_time

__all__ = ["run"]


def run(args: argparse.Namespace) -> None:
    """Partition time of random graphs (Rust) against a pure-Python breadth-first search."""
    from cdl import graph

    rng = np.random.default_rng(0)
    print(f"{'d':>6} {'density':>8} {'partition ms':>13} {'python BFS ms':>14} {'ratio':>7}")
    for d in (100, 1000, 2000):
        g = rng.random((d, d + 1)) < args.density
        t_rust = best_time(partial(graph.partition, g))
        t_py = best_time(partial(_python_partition, g), repeats=1)
        print(
            f"{d:>6} {args.density:>8.2f} {1e3 * t_rust:>13.3f} {1e3 * t_py:>14.3f} "
            f"{t_py / t_rust:>6.0f}x"
        )


def _python_partition(g: np.ndarray) -> tuple[set[int], set[int]]:
    """Baseline: breadth-first search in pure Python over adjacency lists."""
    d = g.shape[0]
    children = [np.flatnonzero(g[:, i]).tolist() for i in range(d)]
    parents = [np.flatnonzero(g[j, :d]).tolist() for j in range(d)]

    def closure(start: list[int], nxt: list[list[int]]) -> set[int]:
        seen, stack = set(start), list(start)
        while stack:
            for w in nxt[stack.pop()]:
                if w not in seen:
                    seen.add(w)
                    stack.append(w)
        return seen

    controllable = closure(np.flatnonzero(g[:, d]).tolist(), children)
    return controllable, closure(sorted(controllable), parents) - controllable
