"""Benchmarks (``cdl bench TARGET``): every timer and benchmark of the package lives here.

Each target is a module with a ``run(args)`` function, listed in :data:`TARGETS`; it prints a
small table. Ratios are against a baseline measured in the same process, or against the
reference figures of the authors' release (:mod:`cdl.bench.reference`, measured once on the
machine kind named there). Tests never time anything.

* ``graph`` (:mod:`cdl.bench.graph`) -- the causal-graph partition, Rust vs pure Python;
* ``env`` (:mod:`cdl.bench.envs`) -- ``cdl bench env chemical|physical|manipulation|tabletop``;
* ``kernel`` (:mod:`cdl.bench.kernel`) -- the fused feature kernel vs the tensor formulation;
* ``train`` (:mod:`cdl.bench.train`) -- CDL training updates/s, fused and autograd
  (``--env manipulation|tabletop``: CDL and the baselines at the manipulation sizes);
* ``methods`` (:mod:`cdl.bench.methods`) -- every method's update and prediction cost;
* ``plan`` (:mod:`cdl.bench.plan`) -- the CEM in Rust vs torch, the true-simulator planner;
* ``data`` (:mod:`cdl.bench.data`) -- sampling from a dataset in memory vs memory-mapped;
* ``policies`` (:mod:`cdl.bench.policies`) -- a learned collection policy's cost vs uniform.
"""

from __future__ import annotations

import argparse
import importlib

from cdl.bench.timing import best_time, best_times

__all__ = ["TARGETS", "add_arguments", "best_time", "best_times", "run"]

TARGETS: dict[str, str] = {
    "graph": "graph",
    "env": "envs",
    "kernel": "kernel",
    "train": "train",
    "methods": "methods",
    "plan": "plan",
    "data": "data",
    "policies": "policies",
}
"""``cdl bench`` target -> module of :mod:`cdl.bench` (imported when the target runs)."""

DESCRIPTION = (
    "Run a benchmark and print its numbers, with ratios against a baseline measured in the same "
    "process or against the authors' release (figures in cdl.bench.reference). Targets: graph "
    "(causal-graph partition, Rust vs Python), env NAME (env steps/s: chemical, physical, "
    "manipulation), kernel (fused feature kernel vs torch), train [--env chemical|manipulation|"
    "tabletop] (training updates/s), "
    "methods (every method's update and prediction cost), plan (the CEM planner, Rust vs torch, "
    "and the true-simulator planner), data [N ...] (sampling from N transitions in memory vs "
    "memory-mapped), policies (the learned collection policies' cost vs uniform collection)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", choices=sorted(TARGETS), help="what to benchmark")
    p.add_argument("rest", nargs="*", help="target-specific positional arguments")
    p.add_argument("--density", type=float, default=0.05, help="edge density (graph)")
    p.add_argument(
        "--steps",
        type=int,
        help="env steps per timed round (env benches); rows (kernel); updates (train, methods)",
    )
    p.add_argument(
        "--transitions", type=int, help="transitions to collect (env manipulation, policies)"
    )
    p.add_argument(
        "--env",
        help="environment (train): chemical (the default), manipulation, or tabletop",
    )


def run(args: argparse.Namespace) -> int:
    if getattr(args, "env", None) is not None and args.target != "train":
        raise SystemExit(f"--env applies to `cdl bench train` only, not to {args.target!r}")
    module = importlib.import_module(f"cdl.bench.{TARGETS[args.target]}")
    module.run(args)
    return 0
