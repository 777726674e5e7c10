"""``cdl reproduce chemical|physical``: the paper's dynamics-learning grid and its report.

The grid (Sec. 4.2-4.3, App. D.2) is environments x methods x seeds: chemical graphs
{collider, chain, full} (10 objects, 5 colors) or the physical env, methods
{cdl, reg, modular, gnn, mlp}, 3 seeds. For every (graph, seed) one transition dataset is collected
(the paper trains all methods on the same data) into ``DIR/data/``; each run trains with
:func:`cdl.train.train` into ``DIR/runs/<graph>/<method>/seed<k>/`` (a normal run directory, with a
:class:`~cdl.eval.runs.CurveLogger` for learning curves) and is evaluated with
:func:`cdl.eval.runs.evaluate`. A run whose ``result.json`` already holds an evaluation is
skipped; one with a checkpoint is resumed, so an interrupted reproduction continues where it
stopped.

Runs execute as Ray tasks, one CPU each: by default on a local Ray instance with as many CPUs as
the machine has cores (``--num-cpus`` to change), or on an existing cluster with ``--address``
(every node needs ``cdl`` installed and ``DIR`` on a shared file system). ``--serial`` runs
in-process without Ray. Budget flags scale the protocol down: ``--steps`` (paper: 500K chemical,
2M physical), ``--seeds`` (paper: 3), ``--num-transitions`` (paper: 100K chemical, 2M physical),
``--num-starts`` (paper: 5K prediction start states). ``--budget`` names a preset
(:data:`BUDGETS`): ``standard`` (the default) runs the whole grid with 3 seeds (chemical: 77
minutes of two cores), ``quick`` is a smoke version (6 minutes), ``paper`` the paper's budget.
With fewer steps than the paper, Reg's penalty starts at the same fraction of training
(chemical: 100K of 500K updates).

``DIR/report.md`` holds the paper's Table 1 (graph accuracy, CDL vs Reg) and App. Table 4
(accuracy, recall, precision, F1, ROC AUC at the best-F1 threshold) with the paper's numbers
beside ours, 1-step ID vs OOD prediction (Fig. 6), k-step prediction (App. D.2.2), parameter
counts, and links to the figures in ``DIR/figures/``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "GRAPHS",
    "METHOD_LABELS",
    "PAPER",
    "Budget",
    "Job",
    "build_report",
    "grid_jobs",
    "reproduce",
    "run_job",
]

GRAPHS: dict[str, tuple[str | None, ...]] = {
    "chemical": ("collider", "chain", "full"),
    "physical": (None,),
}
METHODS_ORDER = ("cdl", "reg", "modular", "gnn", "mlp")
METHOD_LABELS = {
    "cdl": "CDL",
    "reg": "Reg",
    "modular": "Modular",
    "gnn": "GNN",
    "mlp": "Monolithic",
}
PAPER_STEPS = {"chemical": 500_000, "physical": 2_000_000}
PAPER_TRANSITIONS = {"chemical": 100_000, "physical": 2_000_000}

PAPER: dict[str, Any] = {
    # App. Table 4 (mean, std over 3 seeds) at the best-F1 threshold; Table 1 is its accuracy row.
    "graph": {
        ("collider", "cdl"): {
            "accuracy": (1.000, 0.000),
            "recall": (1.000, 0.000),
            "precision": (1.000, 0.000),
            "f1": (1.000, 0.000),
            "roc_auc": (1.000, 0.000),
        },
        ("collider", "reg"): {
            "accuracy": (0.994, 0.004),
            "recall": (0.891, 0.086),
            "precision": (0.993, 0.010),
            "f1": (0.937, 0.046),
            "roc_auc": (0.932, 0.042),
        },
        ("chain", "cdl"): {
            "accuracy": (1.000, 0.001),
            "recall": (0.992, 0.012),
            "precision": (1.000, 0.000),
            "f1": (0.996, 0.006),
            "roc_auc": (0.996, 0.006),
        },
        ("chain", "reg"): {
            "accuracy": (0.997, 0.001),
            "recall": (0.942, 0.012),
            "precision": (0.991, 0.012),
            "f1": (0.966, 0.006),
            "roc_auc": (0.990, 0.009),
        },
        ("full", "cdl"): {
            "accuracy": (0.991, 0.001),
            "recall": (0.917, 0.016),
            "precision": (0.968, 0.016),
            "f1": (0.941, 0.009),
            "roc_auc": (0.958, 0.008),
        },
        ("full", "reg"): {
            "accuracy": (0.977, 0.004),
            "recall": (0.794, 0.006),
            "precision": (0.917, 0.051),
            "f1": (0.850, 0.019),
            "roc_auc": (0.956, 0.008),
        },
        **{
            (None, m): {k: (1.0, 0.0) for k in ("accuracy", "recall", "precision", "f1", "roc_auc")}
            for m in ("cdl", "reg")
        },
    },
    # Sec. 4.3 text: chemical collider 1-step prediction accuracy, CDL on ID and OOD states.
    "prediction_1step": {("collider", "cdl"): {"ID": 0.973, "OOD": 0.973}},
}
"""The paper's numbers quoted in the report (from ``reference-facts.md`` / the paper)."""

SMALL_GNN = {"node_dim": 32, "edge_dim": 32, "node_hidden": (32,), "edge_hidden": (32,)}
"""The GNN of the ``quick`` and ``standard`` budgets (the paper's 256-wide one costs seconds per
update on a CPU: about 40x this one)."""
SHORT_RUN_TRAIN: dict[str, Any] = {
    "batch_size": 128,
    "lr": 3e-3,
    "lr_schedule": "cosine",
    "eval_every": 5,
    "eval_batch": 128,
}
"""Training settings of the ``quick`` and ``standard`` budgets: those of ``cdl train --fast``,
for every method alike."""
SHORT_RUN_CDL: dict[str, Any] = {"ema_discount": 0.95}
"""CDL's CMI moving average for short runs (the paper's 0.999 averages over ~10K evaluations)."""
BUDGETS = ("quick", "standard", "paper")
"""Named budgets: ``quick`` (a smoke test, chemical 6 minutes of 2 cores), ``standard`` (the
default: the whole grid, 3 seeds, chemical 77 minutes of 2 cores) and ``paper`` (the paper's
updates, batch and network sizes: thousands of core-hours on a CPU)."""
STANDARD_STEPS = {"chemical": 2_500, "physical": 2_500}


@dataclasses.dataclass
class Budget:
    """The training and evaluation budget of a grid (``DIR/grid.json`` records it)."""

    steps: int
    num_transitions: int
    seeds: int
    num_starts: int = 5000
    horizon: int = 5
    num_objects: int = 10
    name: str = "custom"
    """The named budget this one starts from (:data:`BUDGETS`)."""
    gnn: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides of the GNN config (``quick`` / ``standard``: :data:`SMALL_GNN`)."""
    train: dict[str, Any] = dataclasses.field(default_factory=dict)
    """:class:`cdl.train.TrainConfig` overrides applied to every run alike (``quick`` /
    ``standard``: :data:`SHORT_RUN_TRAIN`)."""
    cdl: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides of the CDL config (``quick`` / ``standard``: :data:`SHORT_RUN_CDL`)."""

    @classmethod
    def for_env(
        cls,
        env: str,
        budget: str = "standard",
        *,
        steps: int | None = None,
        seeds: int | None = None,
        num_transitions: int | None = None,
        num_starts: int | None = None,
    ) -> Budget:
        """The named ``budget`` for ``env``, with any of its numbers overridden."""
        if budget not in BUDGETS:
            raise ValueError(f"budget must be one of {', '.join(BUDGETS)}, got {budget!r}")
        short: dict[str, Any] = {"gnn": SMALL_GNN, "train": SHORT_RUN_TRAIN, "cdl": SHORT_RUN_CDL}
        if budget == "quick":
            base = cls(400, 20_000, 1, num_starts=500, name=budget, **short)
        elif budget == "standard":
            base = cls(STANDARD_STEPS[env], PAPER_TRANSITIONS[env], 3, name=budget, **short)
        else:
            base = cls(PAPER_STEPS[env], PAPER_TRANSITIONS[env], 3, name=budget)
        return dataclasses.replace(
            base,
            steps=steps if steps is not None else base.steps,
            seeds=seeds if seeds is not None else base.seeds,
            num_transitions=num_transitions or base.num_transitions,
            num_starts=num_starts or base.num_starts,
        )

    def validate(self) -> None:
        for name in ("steps", "num_transitions", "seeds", "num_starts", "horizon", "num_objects"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


@dataclasses.dataclass(frozen=True)
class Job:
    """One run of the grid."""

    env: str
    graph: str | None
    method: str
    seed: int
    run_dir: str
    data_dir: str
    train: dict[str, Any]
    """:class:`cdl.train.TrainConfig` fields."""
    num_starts: int
    horizon: int
    curve_every: int

    @property
    def label(self) -> str:
        return f"{self.graph or self.env}/{self.method}/seed{self.seed}"


def _graph_dir(env: str, graph: str | None) -> str:
    return graph if graph is not None else env


def grid_jobs(
    env: str,
    out: str | os.PathLike[str],
    budget: Budget,
    methods: Sequence[str] = METHODS_ORDER,
    graphs: Sequence[str | None] | None = None,
) -> list[Job]:
    """The jobs of the grid, slowest methods first (for better packing on the workers)."""
    from cdl.models import METHODS
    from cdl.models.reg import PAPER_PENALTY

    if env not in GRAPHS:
        raise ValueError(f"env must be one of {sorted(GRAPHS)}, got {env!r}")
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {sorted(METHODS)}")
    graphs = tuple(graphs) if graphs is not None else GRAPHS[env]
    root = Path(out)
    scale = min(1.0, budget.steps / PAPER_STEPS[env])
    cost = {"gnn": 0, "reg": 1, "cdl": 2, "modular": 3, "mlp": 4}
    jobs = []
    for graph in graphs:
        for seed in range(budget.seeds):
            data_dir = root / "data" / f"{_graph_dir(env, graph)}-seed{seed}"
            for method in methods:
                run_dir = str(root / "runs" / _graph_dir(env, graph) / method / f"seed{seed}")
                model: dict[str, Any] = {}
                if method == "reg":
                    model["penalty_start"] = round(PAPER_PENALTY[env][1] * scale)
                if method == "gnn":
                    model.update(budget.gnn)
                if method == "cdl":
                    model.update(budget.cdl)
                train = {
                    "env": env,
                    "method": method,
                    "seed": seed,
                    "out": run_dir,
                    "data": str(data_dir),
                    "num_transitions": budget.num_transitions,
                    "steps": budget.steps,
                    "num_threads": 1,
                    "progress": False,
                    **budget.train,
                    "model": model,
                }
                if env == "chemical":
                    train.update(graph=graph, num_objects=budget.num_objects)
                jobs.append(
                    Job(
                        env,
                        graph,
                        method,
                        seed,
                        run_dir,
                        str(data_dir),
                        train,
                        budget.num_starts,
                        budget.horizon,
                        max(1, budget.steps // 20),
                    )
                )
    jobs.sort(key=lambda j: (cost.get(j.method, 5), j.label))
    return jobs


def _finished(job: Job) -> bool:
    path = Path(job.run_dir) / "result.json"
    if not path.exists():
        return False
    evaluation = json.loads(path.read_text()).get("evaluation")
    return bool(evaluation) and evaluation["prediction"]["horizon"] == job.horizon


def collect_data(job: Job) -> None:
    """Collect the dataset of ``job``'s (graph, seed) exactly as :func:`cdl.train.train` would."""
    from cdl.data import DEFAULT_POLICY, collect, make_env
    from cdl.train import TrainConfig

    if (Path(job.data_dir) / "spec.json").exists() and any(Path(job.data_dir).glob("chunk-*")):
        return
    config = TrainConfig.from_dict({**job.train, "data": None})
    env = make_env(config.env, config.collect_envs, config.seed, **config.env_arguments())
    collect(
        env,
        job.train["num_transitions"],
        policy=DEFAULT_POLICY[config.env],
        seed=config.seed,
        out_dir=job.data_dir,
        env_name=config.env,
        env_kwargs=config.env_arguments(),
    )


RAY_JOB_OPTIONS: dict[str, Any] = {
    "num_cpus": 1,
    "max_retries": 0,
    # One CPU per job, so one Rust thread too: rayon's pool and the fused passes' spinning
    # team would otherwise take every core in each worker process and contend.
    "runtime_env": {"env_vars": {"RAYON_NUM_THREADS": "1"}},
}
"""``ray.remote`` options of a grid job."""


def run_job(job: Job) -> dict[str, Any]:
    """Train (or resume) and evaluate one run; returns a short summary. Safe to call again."""
    import torch

    from cdl.eval.runs import CurveLogger, evaluate
    from cdl.train import TrainConfig, train

    torch.set_num_threads(1)
    run_dir = Path(job.run_dir)
    start = time.perf_counter()
    if not _finished(job):
        if not (run_dir / "result.json").exists():
            config = TrainConfig.from_dict(job.train)
            resume = (run_dir / "checkpoint").exists()
            truth = _env_truth(config)
            logger = CurveLogger(run_dir, job.curve_every, truth)
            train(config, resume=resume, callback=logger)
        evaluate(run_dir, num_starts=job.num_starts, horizon=job.horizon)
    result = json.loads((run_dir / "result.json").read_text())
    return {
        "label": job.label,
        "wall_time_s": time.perf_counter() - start,
        "train_wall_time_s": result.get("wall_time_s"),
    }


def _env_truth(config: Any) -> np.ndarray | None:
    from cdl.data import make_env

    env = make_env(config.env, 1, config.seed, **config.env_arguments())
    return env.ground_truth_graph() if hasattr(env, "ground_truth_graph") else None


def _run_all(
    jobs: list[Job],
    *,
    serial: bool,
    address: str | None,
    num_cpus: int | None,
) -> list[str]:
    """Run ``jobs``; a failing run is reported and the others go on. Returns the failures."""
    failures: list[str] = []

    def report(n: int, job: Job, info: dict[str, Any] | None, error: Exception | None) -> None:
        if error is None:
            assert info is not None
            print(f"[{n}/{len(jobs)}] {job.label} done in {info['wall_time_s']:.0f} s")
        else:
            failures.append(f"{job.label}: {type(error).__name__}: {error}")
            print(f"[{n}/{len(jobs)}] {job.label} FAILED: {failures[-1]}")

    if not jobs:
        return failures
    if serial:
        for n, job in enumerate(jobs, 1):
            try:
                report(n, job, run_job(job), None)
            except Exception as exc:
                report(n, job, None, exc)
        return failures
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is an optional extra
        raise RuntimeError(
            "cdl reproduce runs its grid on Ray: pip install 'cdl[ray]', or pass --serial"
        ) from exc
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(
            num_cpus=num_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            log_to_driver=False,
        )
    try:
        remote = ray.remote(**RAY_JOB_OPTIONS)(run_job)
        pending = {remote.remote(job): job for job in jobs}
        count = 0
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(done[0])
            count += 1
            try:
                report(count, job, ray.get(done[0]), None)
            except Exception as exc:
                report(count, job, None, exc)
    finally:
        ray.shutdown()
    return failures


def reproduce(
    env: str,
    out: str | os.PathLike[str],
    budget: Budget,
    *,
    methods: Sequence[str] = METHODS_ORDER,
    graphs: Sequence[str | None] | None = None,
    serial: bool = False,
    address: str | None = None,
    num_cpus: int | None = None,
) -> Path:
    """Run (or continue) the grid and write ``out/report.md``; returns the report's path."""
    budget.validate()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    grid_path = root / "grid.json"
    grid = {"env": env, "budget": budget.to_dict()}
    if grid_path.exists():
        stored = json.loads(grid_path.read_text())
        if stored != grid:
            raise ValueError(
                f"{root} holds a grid with other settings ({stored}); use another --out "
                "or the same budget flags to continue it"
            )
    else:
        grid_path.write_text(json.dumps(grid, indent=2))
    jobs = grid_jobs(env, root, budget, methods, graphs)
    todo = [j for j in jobs if not _finished(j)]
    print(f"{len(jobs)} runs in the grid, {len(jobs) - len(todo)} already finished")
    start = time.perf_counter()
    seen: set[str] = set()
    for job in todo:
        if job.data_dir not in seen:
            seen.add(job.data_dir)
            collect_data(job)
    failures = _run_all(todo, serial=serial, address=address, num_cpus=num_cpus)
    elapsed = time.perf_counter() - start
    path = build_report(root, env, budget, wall_time_s=elapsed, methods=methods, graphs=graphs)
    if failures:
        raise RuntimeError(
            f"{len(failures)} run(s) failed (the report at {path} covers the others; rerun to "
            "retry them):\n" + "\n".join(failures)
        )
    return path


# ------------------------------------------------------------------------------------ report
def _load_results(root: Path, env: str, graphs: Sequence[str | None]) -> dict[tuple, list[dict]]:
    """``{(graph, method): [result.json of each seed, by seed]}`` of the evaluated runs."""
    out: dict[tuple, list[dict]] = {}
    for graph in graphs:
        gdir = root / "runs" / _graph_dir(env, graph)
        if not gdir.exists():
            continue
        for mdir in sorted(p for p in gdir.iterdir() if p.is_dir()):
            seeds = sorted(mdir.glob("seed*/result.json"), key=lambda p: int(p.parent.name[4:]))
            results = [json.loads(p.read_text()) for p in seeds]
            results = [r for r in results if r.get("evaluation")]
            if results:
                out[(graph, mdir.name)] = results
    return out


def _ms(values: Sequence[float], scale: float = 1.0, digits: int = 3) -> str:
    arr = np.asarray(values, dtype=np.float64) * scale
    if arr.size == 0 or np.isnan(arr).all():
        return "n/a"
    return f"{np.nanmean(arr):.{digits}f} ± {np.nanstd(arr):.{digits}f}"


def _paper(graph: str | None, method: str, key: str, scale: float = 1.0, digits: int = 3) -> str:
    entry = PAPER["graph"].get((graph, method))
    if entry is None:
        return "n/a"
    mean, std = entry[key]
    return f"{mean * scale:.{digits}f} ± {std * scale:.{digits}f}"


def _graph_label(env: str, graph: str | None, budget: Budget) -> str:
    return f"Chemical ({graph})" if env == "chemical" else env.capitalize()


def _metric(results: list[dict], key: str) -> list[float]:
    return [r["evaluation"]["graph"][key] for r in results if "graph" in r["evaluation"]]


def _prediction(results: list[dict], cond: str, k: int | None = None) -> list[Any]:
    """Headline prediction metric per seed: ``cond`` is ``"id"`` or a sigma string."""
    values = []
    for r in results:
        pred = r["evaluation"]["prediction"]
        scores = pred["id"] if cond == "id" else pred["ood"].get(cond)
        if scores is None:
            continue
        curve = scores[pred["metric"]]
        values.append(curve if k is None else curve[k])
    return values


def build_report(
    root: str | os.PathLike[str],
    env: str,
    budget: Budget,
    *,
    wall_time_s: float | None = None,
    methods: Sequence[str] = METHODS_ORDER,
    graphs: Sequence[str | None] | None = None,
) -> Path:
    """Write ``root/report.md`` and ``root/figures/*.png`` from the evaluated runs under ``root``.

    Missing runs are reported as missing; nothing is invented."""
    from matplotlib import pyplot as plt

    from cdl import plots
    from cdl.eval.runs import read_curves

    root = Path(root)
    graphs = tuple(graphs) if graphs is not None else GRAPHS[env]
    results = _load_results(root, env, graphs)
    fig_dir = root / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    order = [m for m in methods if any((g, m) in results for g in graphs)]
    lines = [
        f"# Reproduction: {env} (Wang et al., ICML 2022, Sec. 4.2-4.3, App. D.2)",
        "",
        f"Generated {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC} on "
        f"{platform.node()} ({os.cpu_count()} cores).",
        "",
        "## Budget",
        "",
        "| setting | this grid | paper |",
        "|---|---|---|",
        f"| budget | {budget.name} | paper |",
        f"| training updates | {budget.steps:,} | {PAPER_STEPS[env]:,} |",
        f"| transitions | {budget.num_transitions:,} | {PAPER_TRANSITIONS[env]:,} |",
        f"| seeds | {budget.seeds} | 3 |",
        f"| prediction start states | {budget.num_starts:,} (or all held-out) | 5,000 |",
    ]
    if budget.gnn:
        lines.append(f"| GNN size | {budget.gnn} | 256-wide, [256, 256] nets |")
    if budget.train:
        lines.append(f"| training settings (all methods) | {budget.train} | batch 32, lr 3e-4 |")
    if budget.cdl:
        lines.append(f"| CDL settings | {budget.cdl} | CMI EMA discount 0.999 |")
    if wall_time_s is not None:
        lines += ["", f"Wall time of this invocation: {wall_time_s / 60:.1f} min."]
    run_seconds = sum(float(r.get("wall_time_s", 0.0)) for v in results.values() for r in v)
    lines += ["", f"Training time of the evaluated runs, summed: {run_seconds / 3600:.2f} h."]
    runs_done = sum(len(v) for v in results.values())
    expected = len(graphs) * len(methods) * budget.seeds
    lines += ["", f"Evaluated runs: {runs_done} of {expected}."]
    if runs_done < expected:
        lines.append("Missing runs are shown as n/a.")

    # Parameter counts.
    lines += ["", "## Parameter counts", "", "| method | parameters |", "|---|---|"]
    for m in order:
        counts = [
            r["evaluation"]["num_parameters"] for g in graphs for r in results.get((g, m), [])
        ]
        lines.append(f"| {METHOD_LABELS.get(m, m)} | {counts[0]:,} |")

    # Table 1 and App. Table 4.
    graph_methods = [m for m in ("cdl", "reg") if m in order]
    if graph_methods:
        lines += [
            "",
            "## Causal graph accuracy (Table 1)",
            "",
            "Accuracy in % over the d x (d + 1) edges without the diagonal, at the best-F1 "
            "threshold of a linear search (the paper's protocol), mean ± std over seeds; "
            "in brackets: at the method's own threshold (CDL: its epsilon, Reg: 0.5).",
            "",
            "| environment | "
            + " | ".join(f"{METHOD_LABELS[m]} (ours)" for m in graph_methods)
            + " | "
            + " | ".join(f"{METHOD_LABELS[m]} (paper)" for m in graph_methods)
            + " |",
            "|---|" + "---|" * (2 * len(graph_methods)),
        ]
        for g in graphs:
            ours = [
                f"{_ms(_metric(results.get((g, m), []), 'best_accuracy'), 100, 1)} "
                f"({_ms(_metric(results.get((g, m), []), 'accuracy'), 100, 1)})"
                for m in graph_methods
            ]
            paper = [_paper(g, m, "accuracy", 100, 1) for m in graph_methods]
            lines.append(f"| {_graph_label(env, g, budget)} | " + " | ".join(ours + paper) + " |")
        dense = [g for g in graphs if _dense_truth(results, g, graph_methods)]
        if dense:
            names = ", ".join(_graph_label(env, g, budget) for g in dense)
            lines += [
                "",
                f"{names}: the ground truth has every edge, so the best-F1 threshold of the "
                "linear search is any one at or below the lowest score, and every method scores "
                "100% there whatever it learned (ROC AUC is undefined: no absent edge). Only the "
                "accuracy at the method's own threshold (in brackets) measures learning here.",
            ]
        lines += [
            "",
            "## Causal graph quality (App. Table 4)",
            "",
            "At the best-F1 threshold; ROC AUC is threshold-free. Ours / paper.",
            "",
            "| metric | method | "
            + " | ".join(_graph_label(env, g, budget) for g in graphs)
            + " |",
            "|---|---|" + "---|" * len(graphs),
        ]
        for key, label in (
            ("accuracy", "Accuracy"),
            ("recall", "Recall"),
            ("precision", "Precision"),
            ("f1", "F1"),
            ("roc_auc", "ROC AUC"),
        ):
            ours_key = key if key == "roc_auc" else f"best_{key}"
            for m in graph_methods:
                cells = [
                    f"{_ms(_metric(results.get((g, m), []), ours_key))} / {_paper(g, m, key)}"
                    for g in graphs
                ]
                lines.append(f"| {label} | {METHOD_LABELS[m]} | " + " | ".join(cells) + " |")

        # Heatmaps like App. D: ground truth beside each seed.
        lines += ["", "### Learned graphs", ""]
        for g in graphs:
            for m in graph_methods:
                runs = results.get((g, m), [])
                if not runs or runs[0].get("ground_truth") is None:
                    continue
                scores = [np.asarray(r["scores"]) for r in runs]
                thresholds = [_display_threshold(r) for r in runs]
                name = f"graph-{_graph_dir(env, g)}-{m}.png"
                fig = plots.graph_heatmap(
                    scores,
                    np.asarray(runs[0]["ground_truth"], dtype=bool),
                    threshold=thresholds,
                    names=runs[0]["variables"],
                    titles=[f"seed {r['seed']}" for r in runs],
                    title=f"{METHOD_LABELS[m]} on {_graph_label(env, g, budget)} "
                    "(colour capped at the best-F1 threshold)",
                    path=fig_dir / name,
                )
                plt.close(fig)
                lines.append(f"![{m} {_graph_dir(env, g)}](figures/{name})")

    # Prediction.
    lines += ["", "## Prediction on ID and OOD states (Fig. 6, App. D.2.2)", ""]
    for g in graphs:
        runs_g = {m: results[(g, m)] for m in order if (g, m) in results}
        if not runs_g:
            continue
        any_pred = next(iter(runs_g.values()))[0]["evaluation"]["prediction"]
        metric = any_pred["metric"]
        sigmas = list(any_pred["ood"])
        fig_sigma = any_pred["protocol"].get("figure_sigma")
        fig_key = f"{fig_sigma:g}" if fig_sigma is not None else None
        unit = "mean accuracy of the colors" if env == "chemical" else metric
        lines += [
            f"### {_graph_label(env, g, budget)}",
            "",
            f"1-step {unit}, mean ± std over seeds"
            + (f"; OOD: sigma = {fig_key}." if fig_key else " (ID only)."),
            "",
            "| method | ID | " + ("OOD | paper ID | paper OOD |" if fig_key else "paper ID |"),
            "|---|---|" + ("---|---|---|" if fig_key else "---|"),
        ]
        bars: dict[str, dict[str, list[float]]] = {}
        for m, runs in runs_g.items():
            id1 = _prediction(runs, "id", 0)
            row = f"| {METHOD_LABELS.get(m, m)} | {_ms(id1)} |"
            bars[METHOD_LABELS.get(m, m)] = {"ID": id1}
            paper = PAPER["prediction_1step"].get((g, m), {})
            if fig_key:
                ood1 = _prediction(runs, fig_key, 0)
                bars[METHOD_LABELS.get(m, m)][f"OOD (sigma={fig_key})"] = ood1
                row += f" {_ms(ood1)} | {paper.get('ID', 'n/a')} | {paper.get('OOD', 'n/a')} |"
            else:
                row += f" {paper.get('ID', 'n/a')} |"
            lines.append(row)
        name = f"prediction-{_graph_dir(env, g)}.png"
        ylabel = "1-step accuracy" if metric == "accuracy" else "1-step log-likelihood"
        fig = plots.prediction_bars(
            bars, ylabel=ylabel, title=_graph_label(env, g, budget), path=fig_dir / name
        )
        plt.close(fig)
        lines += ["", f"![1-step {_graph_dir(env, g)}](figures/{name})", ""]

        # k-step curves and table.
        conditions = ["id", *sigmas]
        curves: dict[str, dict[str, Any]] = {}
        lines += [
            f"k-step {unit} (k = 1..{len(any_pred['id'][metric])}), mean over seeds:",
            "",
            "| method | condition | "
            + " | ".join(f"k={k + 1}" for k in range(len(any_pred["id"][metric])))
            + " |",
            "|---|---|" + "---|" * len(any_pred["id"][metric]),
        ]
        for cond in conditions:
            label = "ID" if cond == "id" else f"OOD sigma={cond}"
            curves[label] = {}
            for m, runs in runs_g.items():
                values = _prediction(runs, cond)
                if not values:
                    continue
                arr = np.asarray(values, dtype=np.float64)
                curves[label][METHOD_LABELS.get(m, m)] = arr
                mean = arr.mean(axis=0)
                lines.append(
                    f"| {METHOD_LABELS.get(m, m)} | {label} | "
                    + " | ".join(f"{v:.3f}" for v in mean)
                    + " |"
                )
        name = f"kstep-{_graph_dir(env, g)}.png"
        fig = plots.kstep_curves(
            curves,
            ylabel="accuracy" if metric == "accuracy" else "log-likelihood",
            title=_graph_label(env, g, budget),
            path=fig_dir / name,
        )
        plt.close(fig)
        lines += ["", f"![k-step {_graph_dir(env, g)}](figures/{name})", ""]

        # Learning curves.
        histories = {}
        for m in runs_g:
            seeds_dirs = sorted((root / "runs" / _graph_dir(env, g) / m).glob("seed*"))
            hist = [read_curves(p) for p in seeds_dirs]
            hist = [h for h in hist if h]
            if hist:
                histories[METHOD_LABELS.get(m, m)] = hist
        if histories:
            name = f"curves-{_graph_dir(env, g)}.png"
            fig = plots.learning_curves(
                histories, title=_graph_label(env, g, budget), path=fig_dir / name
            )
            plt.close(fig)
            lines += [f"![learning curves {_graph_dir(env, g)}](figures/{name})", ""]

    lines += [
        "",
        "## Notes",
        "",
        "- Graph metrics exclude the diagonal (present for every method by Assumption A3).",
        "- Prediction start states come from the held-out 10% of episodes"
        + (
            "; OOD start states replace the positions by N(0, sigma^2) draws and only the "
            "colors are scored."
            if env == "chemical"
            else " (in-distribution only, as in the paper)."
        ),
        "- The paper reports mean ± std over 3 seeds at 500K updates (chemical); numbers from a "
        "smaller budget are not comparable to them and say so above.",
    ]
    path = root / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _dense_truth(
    results: dict[tuple, list[dict]], graph: str | None, methods: Sequence[str]
) -> bool:
    """Whether the ground truth of ``graph`` (any evaluated run's) has every off-diagonal edge."""
    for m in methods:
        for r in results.get((graph, m), []):
            if r.get("ground_truth") is not None:
                truth = np.asarray(r["ground_truth"], dtype=bool)
                return bool(truth[~np.eye(truth.shape[0], truth.shape[1], dtype=bool)].all())
    return False


def _display_threshold(result: dict[str, Any]) -> float:
    """The best-F1 threshold if positive, else the method's own (heatmap colours need > 0)."""
    best = result["evaluation"].get("graph", {}).get("best_threshold")
    if best is not None and best > 0:
        return float(best)
    return float(result["threshold"])


def main(args: Any) -> int:
    """``cdl reproduce ENV ...`` (flags in :mod:`cdl.cli`)."""
    name = "quick" if args.quick else args.budget
    budget = Budget.for_env(
        args.env,
        name,
        steps=args.steps,
        seeds=args.seeds,
        num_transitions=args.num_transitions,
        num_starts=args.num_starts,
    )
    out = args.out or f"reproduce-{args.env}{'' if name == 'standard' else '-' + name}"
    graphs = args.graphs if args.env == "chemical" else None
    if args.graphs and args.env != "chemical":
        raise SystemExit("--graphs applies to the chemical env only")
    _print_parameter_counts(args.env, budget, args.methods or METHODS_ORDER)
    path = reproduce(
        args.env,
        out,
        budget,
        methods=args.methods or METHODS_ORDER,
        graphs=graphs,
        serial=args.serial,
        address=args.address,
        num_cpus=args.num_cpus,
    )
    print(f"report: {path}")
    return 0


def parameter_counts(env: str, budget: Budget, methods: Sequence[str]) -> dict[str, int]:
    """Trainable parameters of each method's model for ``env`` under ``budget``."""
    from cdl.data import make_env
    from cdl.models import METHODS
    from cdl.models.predictor import num_parameters

    kwargs: dict[str, Any] = {"num_objects": budget.num_objects} if env == "chemical" else {}
    spec = make_env(env, 1, 0, **kwargs).variables
    counts = {}
    for m in methods:
        cls = METHODS[m]
        cfg = cls.Config.for_env(env, GRAPHS[env][0]).to_dict()
        if m == "gnn":
            cfg.update(budget.gnn)
        counts[m] = num_parameters(cls(spec, cls.Config.from_dict(cfg)))
    return counts


def _print_parameter_counts(env: str, budget: Budget, methods: Sequence[str]) -> None:
    print("parameters per method:")
    for m, count in parameter_counts(env, budget, methods).items():
        print(f"  {METHOD_LABELS.get(m, m):>10}: {count:>10,}")


def benchmark_methods(args: Any) -> None:
    """``cdl bench methods``: update and prediction cost of every method at the paper's sizes on
    chemical (10 objects), and the grid time those costs imply on this machine."""
    import torch

    from cdl.bench import best_time
    from cdl.data import make_env
    from cdl.models import METHODS
    from cdl.models.predictor import num_parameters

    torch.set_num_threads(1)
    spec = make_env("chemical", 1, 0, num_objects=10).variables
    d = len(spec)
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(rng.normal(0, 0.01, (32, 4, d)).astype(np.float32))
    obs[:, :, 0::3] = torch.from_numpy(rng.integers(0, 5, (32, 4, 10)).astype(np.float32))
    actions = torch.from_numpy(rng.integers(0, spec.action.n, (32, 3)))
    steps = args.steps or PAPER_STEPS["chemical"]
    print(
        f"chemical, 10 objects, batch 32, H = 3, one thread; grid = 3 graphs x 3 seeds, "
        f"{steps:,} updates, 5K x 5 x 5 prediction steps per run"
    )
    print(
        f"{'method':>10} {'params':>9} {'ms/update':>10} {'ms/1K pred':>11} {'grid h (1 core)':>16}"
    )
    total = 0.0
    for name in METHODS_ORDER:
        cls = METHODS[name]
        model = cls(spec, cls.Config.for_env("chemical", "collider"))
        opt = torch.optim.Adam(model.parameters(), lr=3e-4, fused=True)  # as cdl.train

        def update(model: Any = model, opt: Any = opt) -> None:
            model.update(obs, actions, 1, opt)

        model.train()
        t_update = best_time(update, repeats=3)
        model.eval()
        batch = obs[:, 0].repeat(4, 1)[:100]
        act = actions[:, 0].repeat(4)[:100]

        def predict(model: Any = model, x: Any = batch, a: Any = act) -> None:
            with torch.no_grad():
                model.predict(x, a)

        t_pred = best_time(predict, repeats=3) * 10  # per 1000 predictions
        run_s = steps * t_update + 5000 * 5 * 5 * t_pred / 1000
        total += 9 * run_s
        print(
            f"{METHOD_LABELS[name]:>10} {num_parameters(model):>9,} {1e3 * t_update:>10.1f} "
            f"{1e3 * t_pred:>11.1f} {9 * run_s / 3600:>16.1f}"
        )
    cores = os.cpu_count() or 1
    print(
        f"full chemical grid: {total / 3600:.0f} core-hours, ~{total / 3600 / cores:.0f} h on "
        f"{cores} cores (load average now {os.getloadavg()[0]:.1f})"
    )
