"""Benchmarks (``cdl bench TARGET``). They print numbers and ratios; tests never time anything.

Each target is a function registered in ``TARGETS``; it receives the parsed arguments and prints
a small table. Ratios are always against a baseline measured in the same process, or against
the reference figures of the authors' release measured on this kind of machine (named in the
output).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

Target = Callable[[argparse.Namespace], None]


def best_time(fn: Callable[[], object], repeats: int = 5) -> float:
    """Best wall time of ``repeats`` calls of ``fn`` in seconds (after one warm-up call)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _bench_graph(args: argparse.Namespace) -> None:
    from cdl import graph

    rng = np.random.default_rng(0)
    print(f"{'d':>6} {'density':>8} {'partition ms':>13} {'python BFS ms':>14} {'ratio':>7}")
    for d in (100, 1000, 2000):
        g = rng.random((d, d + 1)) < args.density
        t_rust = best_time(lambda g=g: graph.partition(g))
        t_py = best_time(lambda g=g: _python_partition(g), repeats=1)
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


ENV_BENCHES: dict[str, Target] = {}
"""``cdl bench env NAME``: one entry per environment, registered by the environment's module."""


def _bench_manipulation(args: argparse.Namespace) -> None:
    from cdl.envs.manipulation.bench import run

    run(args)


ENV_BENCHES["manipulation"] = _bench_manipulation


def _bench_physical(args: argparse.Namespace) -> None:
    from cdl.envs.physical import benchmark

    benchmark(args)


ENV_BENCHES["physical"] = _bench_physical


def _bench_chemical(args: argparse.Namespace) -> None:
    from cdl.envs.chemical import benchmark

    benchmark(args)


ENV_BENCHES["chemical"] = _bench_chemical


def _bench_env(args: argparse.Namespace) -> None:
    if not args.rest or args.rest[0] not in ENV_BENCHES:
        raise SystemExit(f"usage: cdl bench env {{{','.join(sorted(ENV_BENCHES))}}}")
    ENV_BENCHES[args.rest[0]](args)


def _bench_train(args: argparse.Namespace) -> None:
    import os

    from cdl.train import RELEASE_UPDATES_PER_S, bench_updates

    load = os.getloadavg()[0]
    print(f"CDL training updates/s on chemical collider10 (--steps updates; load {load:.2f})")
    print(
        f"{'setting':<46} {'batch':>5} {'H':>2} {'upd/s':>8} {'samples/s':>10} {'vs 3.1':>8} "
        f"{'upd/CPU-s':>10}"
    )
    for row in bench_updates(args.steps or 200):
        print(
            f"{row['setting']:<46} {row['batch']:>5} {row['horizon']:>2} "
            f"{row['updates_per_s']:>8.1f} {row['samples_per_s']:>10.0f} "
            f"{row['vs_release']:>7.1f}x {row['updates_per_cpu_s']:>10.1f}"
        )
    print(f"release baseline: {RELEASE_UPDATES_PER_S} updates/s (batch 64, [64, 64] extractors)")


TARGETS: dict[str, Target] = {"graph": _bench_graph, "env": _bench_env, "train": _bench_train}


def _bench_methods(args: argparse.Namespace) -> None:
    from cdl.reproduce import benchmark_methods

    benchmark_methods(args)


TARGETS["methods"] = _bench_methods


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", choices=sorted(TARGETS), help="what to benchmark")
    p.add_argument("rest", nargs="*", help="target-specific positional arguments")
    p.add_argument("--density", type=float, default=0.05, help="edge density (graph)")
    p.add_argument("--steps", type=int, help="env steps per timed round (env benches)")
    p.add_argument("--transitions", type=int, help="transitions to collect (env manipulation)")


def run(args: argparse.Namespace) -> int:
    TARGETS[args.target](args)
    return 0
