"""The ``cdl`` command line.

Each subcommand is one ``_add_<name>`` function below that declares its flags and points at a
handler; handlers import heavy modules (torch, robosuite) lazily so that ``cdl --help`` is fast.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

from cdl._config_file import add_config_argument, apply_config_file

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
        try:
            g = np.load(args.file, allow_pickle=False)
        except FileNotFoundError:
            raise ValueError(f"--file {args.file}: no such file") from None
        except (OSError, ValueError, EOFError) as exc:
            raise ValueError(f"--file {args.file}: not a .npy array ({exc})") from exc
    else:
        g, given_names = graph.paper_example()
        print("Causal graph of the paper's Fig. 2 (rows = effect at t+1, columns = cause at t):")
    g = graph.as_graph(g, args.threshold)
    names = list(given_names) or [f"s{i}" for i in range(g.shape[0])]
    print(graph.format_graph(g, names))
    print(graph.partition(g).describe(names))
    kept = graph.abstraction(g).kept
    print(f"      abstraction: phi(s) = ({', '.join(names[i] for i in kept)})")
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    from cdl import bench

    p = sub.add_parser(
        "bench", help="run a benchmark and print its numbers", description=bench.DESCRIPTION
    )
    bench.add_arguments(p)
    p.set_defaults(func=bench.run)


def _add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect",
        help="collect a transition dataset (parallel, chunked, resumable)",
        description="Collect transitions with the environment's collection policy into DIR "
        "(spec.json + chunk-NNNNNN.npz). Rerunning the same command continues an interrupted "
        "collection; the data do not depend on --workers. --policy preddiff|curiosity learns the "
        "policy jointly with CDL (chemical, physical: the intervention; manipulation: the skill "
        "agent), and on chemical and physical --policy uniform runs the same loop (DIR/data is "
        "the dataset; see docs/collection-policies.md).",
    )
    from cdl.policies.cli import JOINT_ENVS, add_arguments

    p.add_argument("env", choices=["manipulation", *JOINT_ENVS], help="environment")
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
    add_arguments(p)
    add_config_argument(p)
    p.set_defaults(func=_run_collect)


def _run_collect(args: argparse.Namespace) -> int:
    from cdl.policies.cli import JOINT_ENVS, run

    if args.env in JOINT_ENVS or args.policy != "uniform":
        return run(args)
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
        "skipped and checkpointed ones resumed, so rerunning the command continues; rerun "
        "with more --seeds to add seeds to a grid (its other settings are fixed).",
    )
    p.add_argument(
        "env",
        help="environment family with a reproduction grid: chemical, physical, manipulation "
        "(robosuite), tabletop, or one registered with cdl.envs.register_family; or "
        "'policies', the collection-policy "
        "comparison on chemical full10 (PredDiff, Uniform, Curiosity); or 'tasks', the "
        "downstream-task grid (Match on the chemical graphs, goal reaching on physical) over "
        "the dynamics grids of those families",
    )
    p.add_argument("--out", default=None, help="grid directory (default reproduce-ENV[-BUDGET])")
    p.add_argument(
        "--budget",
        choices=["quick", "standard", "paper"],
        default="standard",
        help="quick: 1 seed, 400 updates (a smoke test); standard (default): the whole grid "
        "with 3 seeds, 2,500 updates at batch 128 (manipulation 5,000, tabletop 20,000); "
        "paper: the paper's 500K / 2M / 1.8M updates at batch 32 and its network sizes "
        "(thousands of core-hours on a CPU); BENCHMARKS.md has the measured times",
    )
    p.add_argument("--quick", action="store_true", help="shorthand for --budget quick")
    p.add_argument("--steps", type=int, help="training updates per run (paper 500K / 2M)")
    p.add_argument("--seeds", type=int, help="seeds per cell (paper 3)")
    p.add_argument("--num-transitions", type=int, help="transitions per dataset (paper 100K/2M)")
    p.add_argument("--num-starts", type=int, help="prediction start states (paper 5000)")
    p.add_argument(
        "--methods",
        nargs="+",
        help="methods to run (default: the paper's five, cdl reg modular gnn mlp; any other "
        "registered method, e.g. nps, when named)",
    )
    p.add_argument(
        "--graphs",
        nargs="+",
        help="subset of the env's variants, the chemical graphs (default all)",
    )
    tasks = p.add_argument_group("tasks only (cdl reproduce tasks)")
    tasks.add_argument(
        "--families",
        nargs="+",
        help="families of the task grid (default chemical physical); each family's dynamics "
        "grid is OUT/FAMILY, as `cdl reproduce FAMILY --out OUT/FAMILY` makes it",
    )
    tasks.add_argument(
        "--task-rounds",
        type=int,
        help="episode rounds of task learning per env (quick 1, standard 4; paper: as many as "
        "Table 10's reward-predictor updates take)",
    )
    tasks.add_argument(
        "--eval-episodes",
        type=int,
        help="ID and OOD evaluation episodes per task run (paper 100; quick 4)",
    )
    p.add_argument("--address", help="address of an existing Ray cluster (default: local)")
    p.add_argument("--num-cpus", type=int, help="local Ray CPUs (default: all cores)")
    p.add_argument("--serial", action="store_true", help="run in this process, without Ray")
    add_config_argument(p)
    p.set_defaults(func=_run_reproduce)


def _run_reproduce(args: argparse.Namespace) -> int:
    if args.env == "tasks":  # the downstream-task grid (cdl.tasks.grid)
        from cdl.tasks.grid import main as tasks_main

        return tasks_main(args)
    given = [
        f
        for f in ("families", "task_rounds", "eval_episodes")
        if getattr(args, f, None) is not None
    ]
    if given:
        flag = "--" + given[0].replace("_", "-")
        raise ValueError(f"{flag} applies to `cdl reproduce tasks` only")
    if args.env == "policies":  # the collection-policy comparison (cdl.policies.compare)
        from cdl.policies.compare import main as compare_main

        return compare_main(args)
    from cdl.reproduce import main

    return main(args)


def _add_train(sub: argparse._SubParsersAction) -> None:
    from cdl.train.cli import add_arguments

    p = sub.add_parser(
        "train",
        help="learn a causal dynamics model (CDL or a baseline) on an environment",
        description="Collect transitions from the environment with its default policy "
        "(chemical: random, physical: scripted), train the dynamics model and report its causal "
        "graph, state partition and abstraction. Writes DIR/result.json (scores, graph, "
        "partition, metrics vs the ground truth), DIR/graph.png, TensorBoard logs in DIR/tb and "
        "checkpoints every few minutes; --resume DIR continues an interrupted run exactly. "
        "Defaults are the paper's settings (App. C.2); every setting is a field of "
        "cdl.train.TrainConfig.",
    )
    add_arguments(p)
    add_config_argument(p)
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    from cdl.train.cli import main

    return main(args)


def _add_task(sub: argparse._SubParsersAction) -> None:
    from cdl.tasks.cli import add_arguments

    p = sub.add_parser(
        "task",
        help="learn a downstream task with a trained model: reward predictor + CEM planning",
        description="Load the model of a finished `cdl train` run (frozen), learn the task's "
        "reward predictor online in the model's abstract state while planning with the CEM "
        "(Table 10 settings of the environment), then evaluate on in-distribution and "
        "out-of-distribution episodes beside the true-simulator planner (the ceiling) and "
        "random actions. Writes DIR/result.json, DIR/curve.png, DIR/rewards.png, the agent, "
        "TensorBoard logs in DIR/tb and checkpoints at the ends of episode rounds; --resume DIR "
        "continues an interrupted run exactly.",
    )
    add_arguments(p)
    add_config_argument(p)
    p.set_defaults(func=_run_task)


def _run_task(args: argparse.Namespace) -> int:
    from cdl.tasks.cli import main

    return main(args)


def _add_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "data",
        help="inspect a user's own transitions and draft the description of their variables",
        description="Read transitions from a dataset directory, an .npz file or a table (.csv, "
        ".parquet, .feather) and print their variables, the number of transitions and episodes. "
        "Without --variables the variables are inferred (integer columns with few values are "
        "categorical): check the summary, then write it with --write-variables and edit it "
        "where the guess is wrong before `cdl train --data PATH --variables SPEC.json`.",
    )
    p.add_argument(
        "action",
        choices=["inspect", "pack"],
        help="inspect: print the variables and counts; pack: write the memory-mapped form of a "
        "dataset directory into --out (cdl.data.mapped), for datasets larger than memory",
    )
    p.add_argument("path", help="a dataset directory, .npz, .csv, .parquet or .feather file")
    p.add_argument(
        "--variables", help="a JSON description of the variables to check the data against"
    )
    p.add_argument(
        "--action-columns",
        nargs="+",
        metavar="COLUMN",
        help="table columns that hold the action (default: 'action' or 'action_0', ...)",
    )
    p.add_argument("--write-variables", metavar="SPEC.json", help="write the description here")
    p.add_argument("--out", metavar="DIR", help="pack: the packed dataset's directory")
    p.set_defaults(func=_run_data)


def _run_data(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from cdl.data.own import TABLE_SUFFIXES, read_transitions

    if args.action == "pack":
        from cdl.data.mapped import pack

        if not args.out:
            raise ValueError("--out: pack needs the directory to write")
        if not Path(args.path).is_dir():
            raise ValueError(f"{args.path}: pack reads a dataset directory (spec.json + chunks)")
        packed = pack(args.path, args.out)
        size = sum(f.stat().st_size for f in Path(args.out).iterdir())
        print(
            f"packed {len(packed):,} transitions of {args.path} into {args.out} "
            f"({size / 2**20:,.1f} MiB); train with: cdl train --data {args.out} ..."
        )
        return 0
    if args.action_columns and Path(args.path).suffix not in TABLE_SUFFIXES:
        raise ValueError(f"--action-columns applies to tables ({', '.join(TABLE_SUFFIXES)})")
    if args.action_columns and args.variables:
        raise ValueError("--action-columns: name the columns in the --variables file instead")
    dataset = read_transitions(args.path, args.variables, action_columns=args.action_columns)
    how = "as described" if args.variables else "inferred: check them"
    print(f"{args.path}: {len(dataset):,} transitions in {dataset.num_episodes:,} episodes")
    print(f"variables ({how}):")
    print(dataset.spec.summary())
    if args.write_variables:
        description = dataset.spec.to_dict()
        if args.action_columns:
            description["action"]["columns"] = list(args.action_columns)  # type: ignore[index]
        Path(args.write_variables).write_text(json.dumps(description, indent=2) + "\n")
        print(
            f"wrote {args.write_variables}; train with: cdl train --data {args.path} "
            f"--variables {args.write_variables}"
        )
    return 0


def _add_stability(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stability",
        help="agreement of the graphs of several runs (seeds) where no ground truth is known",
        description="Compare the learned graphs of two or more training runs (e.g. seeds on a "
        "user's own data): each edge's frequency, the share of edges all runs agree on (the "
        "stability score) and the mean pairwise structural Hamming distance; --out writes the "
        "numbers as JSON and a heatmap of the edge frequencies as PNG.",
    )
    p.add_argument("runs", nargs="+", metavar="DIR", help="run directories of `cdl train`")
    p.add_argument("--out", metavar="PREFIX", help="write PREFIX.json and PREFIX.png")
    p.set_defaults(func=_run_stability)


def _run_stability(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from cdl.eval.stability import stability_of_runs

    if len(args.runs) < 2:
        raise ValueError("runs: give two or more run directories")
    report = stability_of_runs(args.runs)
    result = json.loads((Path(args.runs[0]) / "result.json").read_text())
    names = list(result["variables"])
    cols = [*names, "action"]
    print(f"{report.runs} runs: edges all agree on {report.agreement:.1%} of the possible edges")
    print(f"mean pairwise structural Hamming distance: {report.mean_pairwise_shd:.2f}")
    print("edge frequency (rows = effect, columns = cause):")
    print(" " * 10 + "".join(f"{c[:7]:>8}" for c in cols))
    for j, name in enumerate(names):
        print(f"{name[:9]:>9} " + "".join(f"{v:8.2f}" for v in report.edge_frequency[j]))
    if args.out:
        from matplotlib import pyplot as plt

        from cdl.plots import graph_heatmap

        Path(f"{args.out}.json").write_text(json.dumps(report.to_dict(), indent=2) + "\n")
        fig = graph_heatmap(
            report.edge_frequency,
            None,
            threshold=0.5,
            names=names,
            title=f"edge frequency over {report.runs} runs",
            path=f"{args.out}.png",
        )
        plt.close(fig)
        print(f"wrote {args.out}.json, {args.out}.png")
    return 0


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_graph,
    _add_train,
    _add_bench,
    _add_collect,
    _add_eval,
    _add_reproduce,
    _add_task,
    _add_data,
    _add_stability,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cdl",
        description="Causal Dynamics Learning: learn causal dynamics models, their causal graph "
        "and state abstraction, on fast benchmark environments.",
    )
    from cdl import __version__

    parser.add_argument("--version", action="version", version=f"cdl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command. Errors end it with one line on stderr, never a traceback: exit status
    2 for invalid arguments or files (``ValueError``, ``TypeError``: the message names the
    argument or the file), 1 for failures while running (``OSError``, ``MemoryError``, a run
    directory locked by another process, other ``RuntimeError``), 130 on Ctrl-C."""
    import sys

    parser = build_parser()
    words = list(sys.argv[1:] if argv is None else argv)
    try:
        apply_config_file(parser, words)
    except ValueError as exc:
        command = next((w for w in words if not w.startswith("-")), "")
        print(f"cdl {command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    args = parser.parse_args(words)
    handler: Handler = args.func
    name = f"cdl {args.command}"
    try:
        return handler(args)
    except (ValueError, TypeError) as exc:
        print(f"{name}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except (OSError, MemoryError, RuntimeError) as exc:
        print(f"{name}: failed: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
