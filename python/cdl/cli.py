"""The ``cdl`` command line.

Each subcommand is one ``_add_<name>`` function below that declares its flags and points at a
handler; handlers import heavy modules (torch, robosuite) lazily so that ``cdl --help`` is fast.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

Handler = Callable[[argparse.Namespace], int]


def _add_graph(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "graph",
        help="partition a causal graph into controllable / action-relevant / irrelevant variables",
        description="Print the paper's state partition and abstraction of a (d, d + 1) causal "
        "graph: row = effect, column = cause, last column = the action. Without --file, uses "
        "the example of the paper's Fig. 2.",
    )
    p.add_argument("--file", help=".npy file with a boolean or score (d, d + 1) matrix")
    p.add_argument("--threshold", type=float, help="edge threshold for a score matrix")
    p.set_defaults(func=_run_graph)


def _run_graph(args: argparse.Namespace) -> int:
    import numpy as np

    from cdl import graph

    given_names: Sequence[str] = ()
    if args.file:
        g = np.load(args.file)
    else:
        g, given_names = graph.paper_example()
        print("Causal graph of the paper's Fig. 2 (rows = effect at t+1, columns = cause at t):")
    g = graph.as_graph(g, args.threshold)
    names = list(given_names) or [f"s{i}" for i in range(g.shape[0])]
    print(_format_graph(g, names))
    print(graph.partition(g).describe(names))
    kept = graph.abstraction(g).kept
    print(f"      abstraction: phi(s) = ({', '.join(names[i] for i in kept)})")
    return 0


def _format_graph(g: object, names: Sequence[str]) -> str:
    import numpy as np

    g = np.asarray(g)
    columns = [*names, "a"]
    width = max(len(n) for n in columns) + 1
    header = " " * width + "".join(f"{c:>{width}}" for c in columns)
    rows = [
        f"{names[j]:>{width}}" + "".join(f"{'x' if e else '.':>{width}}" for e in g[j])
        for j in range(g.shape[0])
    ]
    return "\n".join([header, *rows])


def _add_bench(sub: argparse._SubParsersAction) -> None:
    from cdl import bench

    p = sub.add_parser("bench", help="run a benchmark and print its numbers")
    bench.add_arguments(p)
    p.set_defaults(func=bench.run)


def _add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect",
        help="collect a transition dataset (parallel, chunked, resumable)",
        description="Collect transitions with the environment's collection policy into DIR "
        "(spec.json + chunk-NNNNNN.npz). Rerunning the same command continues an interrupted "
        "collection; the data do not depend on --workers.",
    )
    p.add_argument("env", choices=["manipulation"], help="environment")
    p.add_argument(
        "--transitions", type=int, required=True, metavar="N", help="number of transitions N"
    )
    p.add_argument(
        "--workers", type=int, default=1, metavar="W", help="worker processes W (default 1)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory")
    p.add_argument("--seed", type=int, default=0, help="collection seed (default 0)")
    p.add_argument("--horizon", type=int, default=250, help="episode length (default 250)")
    p.add_argument(
        "--episodes-per-chunk", type=int, default=4, help="episodes per chunk file (default 4)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_collect)


def _run_collect(args: argparse.Namespace) -> int:
    from cdl.envs.manipulation.collect import collect

    result = collect(
        args.out,
        args.transitions,
        args.workers,
        seed=args.seed,
        episodes_per_chunk=args.episodes_per_chunk,
        horizon=args.horizon,
        progress=not args.no_progress,
    )
    print(
        f"{result.transitions} transitions in {result.chunks} chunks at {result.out} "
        f"({result.collected_rows} new, {result.transitions_per_second:.1f} transitions/s)"
    )
    return 0


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate training runs: graph metrics, k-step ID/OOD prediction, parameter count",
        description="Evaluate each run directory written by `cdl train`: graph accuracy, "
        "precision, recall, F1 at the method's threshold and at the best-F1 threshold, ROC AUC; "
        "k-step prediction (k = 1..K) from held-out start states on in-distribution and "
        "out-of-distribution states (the paper's protocol per env). The numbers are stored in "
        "DIR/result.json under 'evaluation'; evaluating twice gives the same numbers.",
    )
    p.add_argument("runs", nargs="+", metavar="DIR", help="run directories")
    p.add_argument(
        "--num-starts", type=int, default=5000, help="held-out start states (default 5000)"
    )
    p.add_argument("--horizon", type=int, default=5, help="prediction steps K (default 5)")
    p.add_argument("--seed", type=int, default=0, help="start-state / OOD noise seed (default 0)")
    p.add_argument(
        "--cmi-bound",
        type=int,
        default=0,
        metavar="N",
        help="also compute an upper bound on the environment's true CMI of every edge from N "
        "dataset transitions (chemical, physical): lists the true edges no estimator can find "
        "at the run's threshold and the missed ones the bound does not rule out (default 0: off)",
    )
    p.set_defaults(func=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    from cdl.eval.runs import main

    return main(args)


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="run the paper's grid (graphs x methods x seeds) on Ray and write a report",
        description="Train and evaluate the paper's grid: chemical graphs {collider, chain, "
        "full} (or the physical env) x methods {cdl, reg, modular, gnn, mlp} x seeds, on a local "
        "Ray instance (one run per core) or a cluster (--address), and write DIR/report.md with "
        "the paper's Table 1 / App. Table 4 / Fig. 6 equivalents and figures. Finished runs are "
        "skipped and checkpointed ones resumed, so rerunning the command continues.",
    )
    p.add_argument("env", choices=["chemical", "physical"], help="environment")
    p.add_argument("--out", default=None, help="grid directory (default reproduce-ENV[-BUDGET])")
    p.add_argument(
        "--budget",
        choices=["quick", "standard", "paper"],
        default="standard",
        help="quick: 1 seed, 400 updates, ~6 min on 2 cores; standard (default): the whole "
        "grid with 3 seeds, 2,500 updates at batch 128 (chemical: 77 min on 2 cores); paper: the "
        "paper's 500K / 2M updates at batch 32 and its network sizes (thousands of core-hours)",
    )
    p.add_argument("--quick", action="store_true", help="shorthand for --budget quick")
    p.add_argument("--steps", type=int, help="training updates per run (paper 500K / 2M)")
    p.add_argument("--seeds", type=int, help="seeds per cell (paper 3)")
    p.add_argument("--num-transitions", type=int, help="transitions per dataset (paper 100K/2M)")
    p.add_argument("--num-starts", type=int, help="prediction start states (paper 5000)")
    p.add_argument("--methods", nargs="+", help="subset of methods (default all five)")
    p.add_argument("--graphs", nargs="+", help="subset of chemical graphs (default all three)")
    p.add_argument("--address", help="address of an existing Ray cluster (default: local)")
    p.add_argument("--num-cpus", type=int, help="local Ray CPUs (default: all cores)")
    p.add_argument("--serial", action="store_true", help="run in this process, without Ray")
    p.set_defaults(func=_run_reproduce)


def _run_reproduce(args: argparse.Namespace) -> int:
    from cdl.reproduce import main

    return main(args)


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="learn a causal dynamics model (CDL or a baseline) on an environment",
        description="Collect transitions from the environment (chemical: random policy, "
        "physical: scripted policy), train the dynamics model and report its causal graph, "
        "state partition and abstraction. Writes DIR/result.json (scores, graph, partition, "
        "metrics vs the ground truth), DIR/graph.png, TensorBoard logs in DIR/tb and "
        "checkpoints every few minutes; --resume DIR continues an interrupted run exactly. "
        "Defaults are the paper's settings (App. C.2).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--env",
        choices=["chemical", "physical", "manipulation"],
        default="chemical",
        help="environment; manipulation trains on a dataset from `cdl collect` (--data DIR)",
    )
    p.add_argument("--graph", default="collider", help="chemical DAG: collider, chain, full, ...")
    p.add_argument("--num-objects", type=int, default=10, help="chemical objects N")
    p.add_argument("--num-colors", type=int, default=5, help="chemical colors C")
    p.add_argument("--method", default="cdl", help="cdl, or a baseline: reg, modular, gnn, mlp")
    p.add_argument("--seed", type=int, default=0, help="seeds the env, data, model and training")
    p.add_argument("--out", help="run directory (default runs/ENV-GRAPHN-METHOD-seedS)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its checkpoint")
    p.add_argument("--steps", type=int, help="training updates (default 500000, the paper's)")
    p.add_argument("--max-minutes", type=float, help="stop after this much training time")
    p.add_argument("--num-transitions", type=int, help="default: chemical 100K, physical 2M")
    p.add_argument("--data", metavar="DIR", help="train on this dataset instead of collecting")
    p.add_argument(
        "--fast",
        action="store_true",
        help="short-run settings: batch 128, lr 3e-3 with cosine decay, CMI EMA 0.95 every 5 "
        "updates on 128 held-out transitions (explicit flags override them)",
    )
    p.add_argument("--batch-size", type=int, help="default 32 (the paper's)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default 3e-4)")
    p.add_argument("--lr-schedule", choices=["constant", "cosine"], help="default constant")
    p.add_argument("--horizon", type=int, help="prediction steps H of the loss (default 3)")
    p.add_argument("--threshold", type=float, help="CMI edge threshold (default: the paper's)")
    p.add_argument("--ema-discount", type=float, help="CMI moving-average discount (0.999)")
    p.add_argument("--eval-every", type=int, help="CMI evaluation period (default 10 updates)")
    p.add_argument("--eval-batch", type=int, help="held-out CMI batch size (default 32)")
    p.add_argument(
        "--average-weights-from",
        type=float,
        metavar="FRACTION",
        help="Polyak averaging: average the weights over the updates after this fraction of "
        "--steps and report that model, its CMI estimated on all held-out transitions "
        "(default: off, the paper's last weights and CMI moving average)",
    )
    p.add_argument("--checkpoint-minutes", type=float, help="default 5")
    p.add_argument("--threads", type=int, default=1, help="torch threads (Rust kernels: all)")
    p.add_argument(
        "--autograd",
        action="store_true",
        help="train with torch autograd instead of the fused Rust update (same loss and "
        "gradients up to rounding, 2-3x slower; for comparison)",
    )
    p.add_argument(
        "--model-arg", action="append", metavar="KEY=VALUE", help="model config field (JSON)"
    )
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="env argument (JSON)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    from cdl.train import main

    return main(args)


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_graph,
    _add_train,
    _add_bench,
    _add_collect,
    _add_eval,
    _add_reproduce,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cdl",
        description="Causal Dynamics Learning: learn causal dynamics models, their causal graph "
        "and state abstraction, on fast benchmark environments.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler: Handler = args.func
    return handler(args)


if __name__ == "__main__":
    raise SystemExit(main())
