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
from functools import partial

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


def _bench_kernel(args: argparse.Namespace) -> None:
    """The fused per-input-linear + masked-max kernel at the ``--fast`` training size (chemical
    collider10: 128 samples x 3 variants, 30 outputs, 31 inputs, d_f 64), against the tensor
    formulation (a matmul per input and a running ``torch.maximum``) in the same process."""
    import torch

    from cdl import _core

    rng = np.random.default_rng(0)
    n, j, f = args.steps or 384, 30, 64
    widths = [5, 1, 1] * 10 + [50]  # colour one-hot, x, y per object; the 50-way action
    starts = np.cumsum([0, *widths]).astype(np.int64)
    k, s = int(starts[-1]), len(widths)
    x = np.zeros((n, k), np.float32)
    for slot, width in enumerate(widths):
        cols = starts[slot] + (rng.integers(width, size=n) if width > 1 else np.zeros(n, int))
        x[np.arange(n), cols] = 1.0 if width > 1 else rng.standard_normal(n)
    w = rng.standard_normal((j, k, f)).astype(np.float32)
    b = rng.standard_normal((j, s, f)).astype(np.float32)
    mask = rng.random((n, j, s)) < 0.97
    mask[:, :, 0] = True
    _, arg = _core.max_features_forward(x, w, b, starts, mask)
    grad = rng.standard_normal((j, n, f)).astype(np.float32)
    wanted = np.array([width != 50 for width in widths])

    xt, wt, bt = torch.from_numpy(x), torch.from_numpy(w), torch.from_numpy(b)
    keep = torch.from_numpy(mask).permute(1, 0, 2)  # [J, N, S]

    def tensor_forward() -> None:
        out = torch.full((j, n, f), float("-inf"))
        for slot in range(s):
            lo, hi = int(starts[slot]), int(starts[slot + 1])
            feat = torch.matmul(xt[:, lo:hi], wt[:, lo:hi]) + bt[:, slot : slot + 1]
            feat = feat.masked_fill(~keep[:, :, slot : slot + 1], float("-inf"))
            out = torch.maximum(out, feat)

    rows = [
        ("tensor formulation, forward", best_time(tensor_forward)),
        ("fused forward", best_time(lambda: _core.max_features_forward(x, w, b, starts, mask))),
        (
            "fused top-2 forward (CMI)",
            best_time(lambda: _core.max_features_top2(x, w, b, starts, mask)),
        ),
        (
            "fused backward, input gradient",
            best_time(lambda: _core.max_features_backward(x, w, starts, arg, grad, wanted)),
        ),
        (
            "fused backward, weights only",
            best_time(
                lambda: _core.max_features_backward(
                    x, w, starts, arg, grad, np.zeros(s, dtype=bool)
                )
            ),
        ),
    ]
    base = rows[0][1]
    print(
        f"fused kernel, N = {n}, J = {j}, S = {s}, F = {f}; torch threads {torch.get_num_threads()}"
    )
    print(f"{'pass':<34} {'ms':>8} {'vs tensor forward':>18}")
    for name, t in rows:
        print(f"{name:<34} {1e3 * t:>8.3f} {base / t:>17.1f}x")

    # CMI's input: all S + 1 pooled variants of one held-out batch (128, the --fast size).
    m = 128
    xm, full = x[:m], np.ones((m, j, s), dtype=bool)

    def top2_then_torch() -> None:
        top_n, arg_n, second_n = _core.max_features_top2(xm, w, b, starts, full)
        top, second = (torch.from_numpy(t).transpose(1, 2)[None] for t in (top_n, second_n))
        arg_t = torch.from_numpy(arg_n).transpose(1, 2)[None]
        ids = torch.arange(s).view(s, 1, 1, 1)
        rest = torch.where(arg_t == ids, second, top).permute(1, 2, 0, 3).reshape(j, f, -1)
        torch.cat([top[0], rest], dim=2)

    cmi_rows = [
        ("top-2 kernel, then torch where/cat", best_time(top2_then_torch)),
        ("fused dropped variants", best_time(lambda: _core.max_features_dropped(xm, w, b, starts))),
    ]
    print(f"\nCMI input, all {s + 1} variants of N = {m} samples")
    for name, t in cmi_rows:
        print(f"{name:<34} {1e3 * t:>8.3f} {cmi_rows[0][1] / t:>17.1f}x")


def _bench_train(args: argparse.Namespace) -> None:
    import os

    from cdl.train import RELEASE_UPDATES_PER_S, bench_updates

    load = os.getloadavg()[0]
    print(f"CDL training updates/s on chemical collider10 (--steps updates; load {load:.2f})")
    rows = bench_updates(args.steps or 200)
    width = max(len("setting"), *(len(row["setting"]) for row in rows))
    autograd = next(r["updates_per_s"] for r in rows if r["autograd_baseline"])
    print(
        f"{'setting':<{width}} {'batch':>5} {'H':>2} {'upd/s':>8} {'samples/s':>10} {'vs 3.1':>8} "
        f"{'vs autograd':>11} {'upd/CPU-s':>10}"
    )
    for row in rows:
        same_sizes = row["batch"] == 32 and row["horizon"] == 3
        ratio = f"{row['updates_per_s'] / autograd:>10.2f}x" if same_sizes else f"{'-':>11}"
        print(
            f"{row['setting']:<{width}} {row['batch']:>5} {row['horizon']:>2} "
            f"{row['updates_per_s']:>8.1f} {row['samples_per_s']:>10.0f} "
            f"{row['vs_release']:>7.1f}x {ratio} {row['updates_per_cpu_s']:>10.1f}"
        )
    print(f"release baseline: {RELEASE_UPDATES_PER_S} updates/s (batch 64, [64, 64] extractors)")
    print("vs autograd: against the paper-size autograd row of this process (same batch and H)")
    print("fused pass only: gradients returned, no Adam step (not a training update: its gap to")
    print("the paper row is what the Adam step costs)")


TARGETS: dict[str, Target] = {
    "graph": _bench_graph,
    "env": _bench_env,
    "kernel": _bench_kernel,
    "train": _bench_train,
}


def _bench_methods(args: argparse.Namespace) -> None:
    from cdl.reproduce import benchmark_methods

    benchmark_methods(args)


TARGETS["methods"] = _bench_methods


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", choices=sorted(TARGETS), help="what to benchmark")
    p.add_argument("rest", nargs="*", help="target-specific positional arguments")
    p.add_argument("--density", type=float, default=0.05, help="edge density (graph)")
    p.add_argument(
        "--steps",
        type=int,
        help="env steps per timed round (env benches); rows (kernel); updates (train)",
    )
    p.add_argument("--transitions", type=int, help="transitions to collect (env manipulation)")


def run(args: argparse.Namespace) -> int:
    TARGETS[args.target](args)
    return 0
