"""``cdl reproduce ENV``: the paper's dynamics-learning grid and its report.

The grid (Sec. 4.2-4.3, App. D.2) is variants x methods x seeds of one environment family
(its registry record, :class:`cdl.envs.EnvFamily`, names the variants, budgets and the paper's
results): chemical graphs {collider, chain, full} (10 objects, 5 colors) or the physical env,
methods {cdl, reg, modular, gnn, mlp} (and ``nps`` when ``--methods`` names it), 3 seeds. For
every (graph, seed) one transition dataset is collected (the paper trains all methods on the
same data) into ``DIR/data/``; each run trains with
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
(:data:`BUDGETS`): ``standard`` (the default) runs the whole grid with 3 seeds, ``quick`` is a
smoke version, ``paper`` the paper's budget (BENCHMARKS.md has the measured times).
With fewer steps than the paper, Reg's penalty starts at the same fraction of training
(chemical: 100K of 500K updates).

``DIR/report.md`` holds the paper's Table 1 (graph accuracy, CDL vs Reg) and App. Table 4
(accuracy, recall, precision, F1, ROC AUC at the best-F1 threshold) with the paper's numbers
beside ours, 1-step ID vs OOD prediction (Fig. 6; with NPS, App. B's Table 3 of CDL vs NPS),
k-step prediction (App. D.2.2), parameter counts, and links to the figures in ``DIR/figures/``.
"""

from __future__ import annotations

import collections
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

from cdl._io import atomic_json, atomic_write
from cdl._jobs import require_ray, run_parallel

__all__ = [
    "BUDGETS",
    "METHODS_ORDER",
    "METHOD_LABELS",
    "Budget",
    "Job",
    "build_report",
    "grid_jobs",
    "reproduce",
    "run_job",
]

METHODS_ORDER = ("cdl", "reg", "modular", "gnn", "mlp")
"""The default methods of the grid; any other registered method (``nps``) runs when named in
``--methods``."""
METHOD_LABELS = {
    "cdl": "CDL",
    "reg": "Reg",
    "modular": "Modular",
    "gnn": "GNN",
    "mlp": "Monolithic",
    "nps": "NPS",
}

SMALL_GNN = {"node_dim": 32, "edge_dim": 32, "node_hidden": (32,), "edge_hidden": (32,)}
"""The GNN of the ``quick`` and ``standard`` budgets (the paper's 256-wide one costs seconds per
update on a CPU: about 40x this one)."""
BUDGETS = ("quick", "standard", "paper")
"""Named budgets: ``quick`` (a smoke test), ``standard`` (the default: the whole grid, 3 seeds,
the family's :attr:`~cdl.envs.EnvFamily.standard_steps`) and ``paper`` (the paper's updates,
batch and network sizes: thousands of core-hours on a CPU). ``quick`` and ``standard`` train
every method with the settings of ``cdl train --fast`` (:data:`cdl.train.FAST_SETTINGS`)."""


def _short_run() -> dict[str, Any]:
    """The ``quick`` / ``standard`` overrides: the GNN, the training and CDL settings."""
    from cdl.train import FAST_SETTINGS

    train = {k: v for k, v in FAST_SETTINGS.items() if k != "model"}
    return {"gnn": SMALL_GNN, "train": train, "cdl": dict(FAST_SETTINGS["model"])}


def _family(env: str) -> Any:
    """The registry record of ``env``; ``ValueError`` unless it has a reproduction grid."""
    from cdl.envs import get_family

    family = get_family(env)
    if family.paper_steps is None:
        raise ValueError(f"env {env!r} has no reproduction grid (its family sets no paper_steps)")
    return family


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
    ``standard``: :data:`cdl.train.FAST_SETTINGS`)."""
    cdl: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides of the CDL config (``quick`` / ``standard``: ``FAST_SETTINGS["model"]``)."""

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
        family = _family(env)
        transitions = family.default_transitions
        if budget == "quick":
            base = cls(400, 20_000, 1, num_starts=500, name=budget, **_short_run())
        elif budget == "standard":
            transitions = family.standard_transitions or transitions
            base = cls(family.standard_steps, transitions, 3, name=budget, **_short_run())
        else:
            transitions = family.paper_transitions or transitions
            base = cls(family.paper_steps, transitions, 3, name=budget)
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

    family = _family(env)
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {sorted(METHODS)}")
    graphs = tuple(graphs) if graphs is not None else family.variants
    root = Path(out)
    scale = min(1.0, budget.steps / family.paper_steps)
    cost = {"gnn": 0, "nps": 0, "reg": 1, "cdl": 2, "modular": 3, "mlp": 4}
    jobs = []
    for graph in graphs:
        for seed in range(budget.seeds):
            data_dir = root / "data" / f"{_graph_dir(env, graph)}-seed{seed}"
            for method in methods:
                run_dir = str(root / "runs" / _graph_dir(env, graph) / method / f"seed{seed}")
                model: dict[str, Any] = {}
                if method == "reg":
                    paper = METHODS[method].Config.for_env(env, graph).to_dict()
                    model["penalty_start"] = round(paper["penalty_start"] * scale)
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
                if family.variant_argument is not None:
                    train[family.variant_argument] = graph
                if "num_objects" in family.config_fields:
                    train["num_objects"] = budget.num_objects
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
    from cdl.data import collect
    from cdl.train import TrainConfig

    if (Path(job.data_dir) / "spec.json").exists() and any(Path(job.data_dir).glob("chunk-*")):
        return
    family = _family(job.env)
    if family.collect_dataset is not None:
        family.collect_dataset(job.data_dir, job.train["num_transitions"], job.seed)
        return
    config = TrainConfig.from_dict({**job.train, "data": None})
    env = family.make(config.collect_envs, config.seed, **config.env_arguments())
    collect(
        env,
        job.train["num_transitions"],
        policy=family.default_policy,
        seed=config.seed,
        out_dir=job.data_dir,
        env_name=config.env,
        env_kwargs=config.env_arguments(),
    )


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


def settings_differ(stored: Any, given: Any) -> bool:
    """Whether two grid records differ in more than their ``seeds``: a grid may grow (or
    shrink) by seeds between invocations, since each run depends only on its own seed, and
    its report covers the seeds of the latest."""

    def strip(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k != "seeds"}
        return value

    return bool(strip(stored) != strip(given))


def _env_truth(config: Any) -> np.ndarray | None:
    env = config.family().make(1, config.seed, **config.env_arguments())
    return env.ground_truth_graph() if hasattr(env, "ground_truth_graph") else None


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
    stored = json.loads(grid_path.read_text()) if grid_path.exists() else None
    if stored is not None and settings_differ(stored, grid):
        raise ValueError(
            f"{root} holds a grid with other settings ({stored}); use another --out "
            "or the same budget flags to continue it"
        )
    if stored != grid:
        atomic_json(grid_path, grid)  # new, or the same grid with another number of seeds
    jobs = grid_jobs(env, root, budget, methods, graphs)
    todo = [j for j in jobs if not _finished(j)]
    if todo and not serial:
        require_ray()  # before any data is collected
    print(f"{len(jobs)} runs in the grid, {len(jobs) - len(todo)} already finished")
    start = time.perf_counter()
    seen: set[str] = set()
    for job in todo:
        if job.data_dir not in seen:
            seen.add(job.data_dir)
            collect_data(job)
    # A failing run is reported and the others go on.
    failures = run_parallel(run_job, todo, serial=serial, address=address, num_cpus=num_cpus)
    elapsed = time.perf_counter() - start if todo else None  # no wall-time line if nothing ran
    path = build_report(root, env, budget, wall_time_s=elapsed, methods=methods, graphs=graphs)
    if failures:
        raise RuntimeError(
            f"{len(failures)} run(s) failed (the report at {path} covers the others; rerun to "
            "retry them):\n" + "\n".join(failures)
        )
    return path


# ------------------------------------------------------------------------------------ report
def _load_results(
    root: Path, env: str, graphs: Sequence[str | None], methods: Sequence[str], seeds: int
) -> dict[tuple, list[dict]]:
    """``{(graph, method): [result.json of each seed, by seed]}`` of the evaluated runs.

    Only the grid's own cells count: runs of other methods or of seeds beyond ``seeds`` that an
    earlier, larger invocation left in the same folder are not part of this report."""
    out: dict[tuple, list[dict]] = {}
    for graph in graphs:
        for method in methods:
            mdir = root / "runs" / _graph_dir(env, graph) / method
            paths = [mdir / f"seed{seed}" / "result.json" for seed in range(seeds)]
            results = [json.loads(p.read_text()) for p in paths if p.exists()]
            results = [r for r in results if r.get("evaluation")]
            if results:
                out[(graph, method)] = results
    return out


def _ms(values: Sequence[float], scale: float = 1.0, digits: int = 3) -> str:
    arr = np.asarray(values, dtype=np.float64) * scale
    if arr.size == 0 or np.isnan(arr).all():
        return "n/a"
    return f"{np.nanmean(arr):.{digits}f} ± {np.nanstd(arr):.{digits}f}"


def _paper(
    family: Any, graph: str | None, method: str, key: str, scale: float = 1.0, digits: int = 3
) -> str:
    entry = family.paper_results.get((graph, method), {}).get(key)
    if entry is None:
        return "n/a"
    mean, std = entry
    if std is None:  # the paper gives no spread
        return f"{mean * scale:.{digits}f}"
    return f"{mean * scale:.{digits}f} ± {std * scale:.{digits}f}"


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


@dataclasses.dataclass
class _Report:
    """The evaluated runs of a grid and where their report goes; one method per section."""

    root: Path
    env: str
    family: Any
    budget: Budget
    methods: Sequence[str]
    graphs: tuple[str | None, ...]
    results: dict[tuple, list[dict]]

    @property
    def fig_dir(self) -> Path:
        return self.root / "figures"

    @property
    def order(self) -> list[str]:
        """The methods with at least one evaluated run, in the requested order."""
        return [m for m in self.methods if any((g, m) in self.results for g in self.graphs)]

    def title(self, graph: str | None) -> str:
        return str(self.family.variant_title(graph))

    def label(self, method: str) -> str:
        return METHOD_LABELS.get(method, method)

    def figure(self, fig: Any, name: str, alt: str) -> str:
        """Save ``fig`` as ``figures/name`` and return its Markdown image line."""
        from matplotlib import pyplot as plt

        plt.close(fig)
        return f"![{alt}](figures/{name})"

    def budget_section(self, wall_time_s: float | None) -> list[str]:
        budget, family = self.budget, self.family
        lines = [
            f"# Reproduction: {self.env} (Wang et al., ICML 2022, Sec. 4.2-4.3, App. D.2)",
            "",
            f"Generated {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC} on "
            f"{platform.node()} ({os.cpu_count()} cores).",
            "",
            "## Budget",
            "",
            "| setting | this grid | paper |",
            "|---|---|---|",
            f"| budget | {budget.name} | paper |",
            f"| training updates | {budget.steps:,} | {family.paper_steps:,} |",
            f"| transitions | {budget.num_transitions:,} | "
            f"{family.paper_transitions or family.default_transitions:,} |",
            f"| seeds | {budget.seeds} | 3 |",
            f"| prediction start states | {budget.num_starts:,} (or all held-out) | 5,000 |",
        ]
        if budget.gnn:
            lines.append(f"| GNN size | {budget.gnn} | 256-wide, [256, 256] nets |")
        if budget.train:
            lines.append(
                f"| training settings (all methods) | {budget.train} | batch 32, lr 3e-4 |"
            )
        if budget.cdl:
            lines.append(f"| CDL settings | {budget.cdl} | CMI EMA discount 0.999 |")
        if wall_time_s is not None:
            lines += ["", f"Wall time of this invocation: {wall_time_s / 60:.1f} min."]
        runs = [r for v in self.results.values() for r in v]
        run_seconds = sum(float(r.get("wall_time_s", 0.0)) for r in runs)
        lines += ["", f"Training time of the evaluated runs, summed: {run_seconds / 3600:.2f} h."]
        expected = len(self.graphs) * len(self.methods) * budget.seeds
        lines += ["", f"Evaluated runs: {len(runs)} of {expected}."]
        if len(runs) < expected:
            lines.append("Missing runs are shown as n/a.")
        return lines

    def parameter_section(self) -> list[str]:
        lines = ["", "## Parameter counts", "", "| method | parameters |", "|---|---|"]
        for m in self.order:
            counts = [
                r["evaluation"]["num_parameters"]
                for g in self.graphs
                for r in self.results.get((g, m), [])
            ]
            lines.append(f"| {self.label(m)} | {counts[0]:,} |")
        return lines

    def graph_section(self) -> list[str]:
        """Table 1, App. Table 4 and the learned graphs' heatmaps (methods with a graph)."""
        methods: list[str] = [m for m in ("cdl", "reg", "nps") if m in self.order]
        if not methods:
            return []
        return (
            self._accuracy_table(methods)
            + self._quality_table(methods)
            + self._partition_table(methods)
            + self._heatmaps(methods)
        )

    def _partition_table(self, methods: list[str]) -> list[str]:
        """The state partition (Sec. 3.2) read from each learned graph at the method's own
        threshold, against the partition of the ground truth."""
        from cdl.graph import partition

        lines = [
            "",
            "## State partition read from the learned graphs",
            "",
            "Controllable / action-relevant / action-irrelevant variables of the graph at the "
            "method's own threshold, against those of the ground truth: the share of variables "
            "with the true label (mean ± std over seeds) and the variables any seed labels "
            "otherwise (how many seeds do, and the label they get).",
            "",
            "| environment | method | true partition | labelled as in the truth | misplaced |",
            "|---|---|---|---|---|",
        ]
        short = {"controllable": "C", "action_relevant": "R", "action_irrelevant": "I"}
        rows = 0
        for g in self.graphs:
            for m in methods:
                runs = self.results.get((g, m), [])
                if not runs or runs[0].get("ground_truth") is None:
                    continue
                names = runs[0]["variables"]
                truth = partition(np.asarray(runs[0]["ground_truth"], dtype=bool)).labels
                shares: list[float] = []
                wrong: collections.Counter[tuple[int, str]] = collections.Counter()
                for r in runs:
                    labels = partition(np.asarray(r["scores"]), float(r["threshold"])).labels
                    pairs = list(enumerate(zip(truth, labels, strict=True)))
                    shares.append(float(np.mean([a == b for _, (a, b) in pairs])))
                    wrong.update((i, b) for i, (a, b) in pairs if a != b)
                true_text = " ".join(
                    f"{short[kind]}: {sum(t == kind for t in truth)}" for kind in short
                )
                misplaced = ", ".join(
                    f"{names[i]} as {short[b]} ({n})" for (i, b), n in sorted(wrong.items())
                )
                lines.append(
                    f"| {self.title(g)} | {self.label(m)} | {true_text} | "
                    f"{_ms(shares, 100, 1)} % | {misplaced or '-'} |"
                )
                rows += 1
        return lines if rows else []

    def _accuracy_table(self, methods: list[str]) -> list[str]:
        lines = [
            "",
            "## Causal graph accuracy (Table 1)",
            "",
            "Accuracy in % over the d x (d + 1) edges without the diagonal, at the best-F1 "
            "threshold of a linear search (the paper's protocol), mean ± std over seeds; "
            "in brackets: at the method's own threshold (CDL: its epsilon, Reg: 0.5, NPS: "
            "0.1 on its parent-selection frequencies, which summarise local dependencies).",
            "",
            "| environment | "
            + " | ".join(f"{self.label(m)} (ours)" for m in methods)
            + " | "
            + " | ".join(f"{self.label(m)} (paper)" for m in methods)
            + " |",
            "|---|" + "---|" * (2 * len(methods)),
        ]
        for g in self.graphs:
            ours = [
                f"{_ms(_metric(self.results.get((g, m), []), 'best_accuracy'), 100, 1)} "
                f"({_ms(_metric(self.results.get((g, m), []), 'accuracy'), 100, 1)})"
                for m in methods
            ]
            paper = [_paper(self.family, g, m, "accuracy", 100, 1) for m in methods]
            lines.append(f"| {self.title(g)} | " + " | ".join(ours + paper) + " |")
        dense = [g for g in self.graphs if _dense_truth(self.results, g, methods)]
        if dense:
            names = ", ".join(self.title(g) for g in dense)
            lines += [
                "",
                f"{names}: the ground truth has every edge, so the best-F1 threshold of the "
                "linear search is any one at or below the lowest score, and every method scores "
                "100% there whatever it learned (ROC AUC is undefined: no absent edge). Only the "
                "accuracy at the method's own threshold (in brackets) measures learning here.",
            ]
        return lines

    def _quality_table(self, methods: list[str]) -> list[str]:
        lines = [
            "",
            "## Causal graph quality (App. Table 4)",
            "",
            "At the best-F1 threshold; ROC AUC is threshold-free. Ours / paper.",
            "",
            "| metric | method | " + " | ".join(self.title(g) for g in self.graphs) + " |",
            "|---|---|" + "---|" * len(self.graphs),
        ]
        for key, label in (
            ("accuracy", "Accuracy"),
            ("recall", "Recall"),
            ("precision", "Precision"),
            ("f1", "F1"),
            ("roc_auc", "ROC AUC"),
        ):
            ours_key = key if key == "roc_auc" else f"best_{key}"
            for m in methods:
                cells = [
                    f"{_ms(_metric(self.results.get((g, m), []), ours_key))} / "
                    f"{_paper(self.family, g, m, key)}"
                    for g in self.graphs
                ]
                lines.append(f"| {label} | {self.label(m)} | " + " | ".join(cells) + " |")
        return lines

    def _heatmaps(self, methods: list[str]) -> list[str]:
        """Heatmaps like App. D: the ground truth beside each seed."""
        from cdl import plots

        lines = ["", "### Learned graphs", ""]
        for g in self.graphs:
            for m in methods:
                runs = self.results.get((g, m), [])
                if not runs or runs[0].get("ground_truth") is None:
                    continue
                name = f"graph-{_graph_dir(self.env, g)}-{m}.png"
                fig = plots.graph_heatmap(
                    [np.asarray(r["scores"]) for r in runs],
                    np.asarray(runs[0]["ground_truth"], dtype=bool),
                    threshold=[_display_threshold(r) for r in runs],
                    names=runs[0]["variables"],
                    titles=[f"seed {r['seed']}" for r in runs],
                    title=f"{self.label(m)} on {self.title(g)} "
                    "(colour capped at the best-F1 threshold)",
                    path=self.fig_dir / name,
                )
                lines.append(self.figure(fig, name, f"{m} {_graph_dir(self.env, g)}"))
                lines += self._object_heatmap(g, m, runs)
        return lines

    def _object_heatmap(self, g: str | None, m: str, runs: list[dict]) -> list[str]:
        """The same graphs between objects (Fig. 5 right) when the variables' names group
        them into objects (``eef_x, eef_y, eef_z``: ``eef``; :func:`cdl.graph.object_groups`)."""
        from cdl import plots
        from cdl.graph import object_graph, object_groups

        groups = object_groups(runs[0]["variables"])
        if not 1 < len(groups) < len(runs[0]["variables"]):
            return []
        name = f"graph-{_graph_dir(self.env, g)}-{m}-objects.png"
        fig = plots.graph_heatmap(
            [object_graph(np.asarray(r["scores"], dtype=np.float64), groups) for r in runs],
            object_graph(np.asarray(runs[0]["ground_truth"], dtype=bool), groups),
            threshold=[_display_threshold(r) for r in runs],
            names=list(groups),
            titles=[f"seed {r['seed']}" for r in runs],
            title=f"{self.label(m)} on {self.title(g)}, between objects (the largest score "
            "of a block)",
            path=self.fig_dir / name,
        )
        return ["", self.figure(fig, name, f"{m} {_graph_dir(self.env, g)} objects")]

    def prediction_section(self) -> list[str]:
        """Fig. 6 (1-step ID vs OOD), App. D.2.2 (k-step) and the learning curves."""
        lines = ["", "## Prediction on ID and OOD states (Fig. 6, App. D.2.2)", ""]
        for g in self.graphs:
            runs_g = {m: self.results[(g, m)] for m in self.order if (g, m) in self.results}
            if runs_g:
                lines += self._one_step(g, runs_g) + self._table3(g, runs_g)
                lines += self._settings(runs_g) + self._k_step(g, runs_g) + self._curves(g)
        return lines

    def _settings(self, runs_g: dict[str, list[dict]]) -> list[str]:
        """The protocol's further OOD settings (manipulation: ``rand`` out of reach), ID and
        OOD on the start states each selects."""
        first = next(iter(runs_g.values()))[0]["evaluation"]["prediction"]
        if not first.get("settings"):
            return []
        described = {x["name"]: x["description"] for x in first["protocol"].get("settings", [])}
        horizon = len(first["id"][first["metric"]])
        unit = self.family.prediction_unit or first["metric"]
        lines = []
        for name in first["settings"]:
            rows = []
            for m, runs in runs_g.items():
                done = [
                    r["evaluation"]["prediction"]["settings"][name]
                    for r in runs
                    if "id" in r["evaluation"]["prediction"].get("settings", {}).get(name, {})
                ]
                if not done:
                    continue
                metric = first["metric"]
                cells = [
                    _ms([x[cond][metric][k] for x in done])
                    for k in (0, horizon - 1)
                    for cond in ("id", "ood")
                ]
                starts = "/".join(str(x["num_starts"]) for x in done)
                rows.append(f"| {self.label(m)} | {starts} | " + " | ".join(cells) + " |")
            head = f"Further OOD setting `{name}`: {described.get(name, name)}."
            if not rows:
                lines += [f"{head} No held-out start state qualifies.", ""]
                continue
            lines += [
                f"{head} {unit} at k = 1 and k = {horizon}, mean ± std over seeds, ID and OOD "
                "on the same start states (starts: per seed):",
                "",
                f"| method | starts | ID k=1 | OOD k=1 | ID k={horizon} | OOD k={horizon} |",
                "|---|---|---|---|---|---|",
                *rows,
                "",
            ]
        return lines

    def _table3(self, g: str | None, runs_g: dict[str, list[dict]]) -> list[str]:
        """App. B, Table 3 (CDL vs NPS, 1-step accuracy in % on ID and OOD states) beside the
        measured numbers, for a variant where the paper reports NPS."""
        if "nps" not in runs_g or (g, "nps") not in self.family.paper_prediction:
            return []
        pred = runs_g["nps"][0]["evaluation"]["prediction"]
        fig_sigma = pred["protocol"].get("figure_sigma")
        if fig_sigma is None:
            return []
        key = f"{fig_sigma:g}"
        methods = [m for m in ("cdl", "nps") if m in runs_g]
        lines = [
            f"Table 3 (App. B): 1-step accuracy (%) on {self.title(g)}, global (CDL) vs local "
            f"(NPS) dependencies; OOD: sigma = {key}. Ours: mean ± std over seeds.",
            "",
            "| states | "
            + " | ".join(f"{self.label(m)} (ours)" for m in methods)
            + " | "
            + " | ".join(f"{self.label(m)} (paper)" for m in methods)
            + " |",
            "|---|" + "---|" * (2 * len(methods)),
        ]
        for label, cond, paper_key in (("in-distribution", "id", "ID"), ("OOD", key, "OOD")):
            ours = [_ms(_prediction(runs_g[m], cond, 0), 100, 1) for m in methods]
            paper = []
            for m in methods:
                value = self.family.paper_prediction.get((g, m), {}).get(paper_key)
                paper.append("n/a" if value is None else f"{100 * value:.1f}")
            lines.append(f"| {label} | " + " | ".join(ours + paper) + " |")
        return [*lines, ""]

    def _one_step(self, g: str | None, runs_g: dict[str, list[dict]]) -> list[str]:
        from cdl import plots

        pred = next(iter(runs_g.values()))[0]["evaluation"]["prediction"]
        metric = pred["metric"]
        fig_sigma = pred["protocol"].get("figure_sigma")
        fig_key = f"{fig_sigma:g}" if fig_sigma is not None else None
        unit = self.family.prediction_unit or metric
        lines = [
            f"### {self.title(g)}",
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
            row = f"| {self.label(m)} | {_ms(id1)} |"
            bars[self.label(m)] = {"ID": id1}
            paper = self.family.paper_prediction.get((g, m), {})
            if fig_key:
                ood1 = _prediction(runs, fig_key, 0)
                bars[self.label(m)][f"OOD (sigma={fig_key})"] = ood1
                row += f" {_ms(ood1)} | {paper.get('ID', 'n/a')} | {paper.get('OOD', 'n/a')} |"
            else:
                row += f" {paper.get('ID', 'n/a')} |"
            lines.append(row)
        name = f"prediction-{_graph_dir(self.env, g)}.png"
        ylabel = "1-step accuracy" if metric == "accuracy" else "1-step log-likelihood"
        fig = plots.prediction_bars(
            bars, ylabel=ylabel, title=self.title(g), path=self.fig_dir / name
        )
        return [*lines, "", self.figure(fig, name, f"1-step {_graph_dir(self.env, g)}"), ""]

    def _k_step(self, g: str | None, runs_g: dict[str, list[dict]]) -> list[str]:
        from cdl import plots

        pred = next(iter(runs_g.values()))[0]["evaluation"]["prediction"]
        metric = pred["metric"]
        horizon = len(pred["id"][metric])
        unit = self.family.prediction_unit or metric
        lines = [
            f"k-step {unit} (k = 1..{horizon}), mean over seeds:",
            "",
            "| method | condition | " + " | ".join(f"k={k + 1}" for k in range(horizon)) + " |",
            "|---|---|" + "---|" * horizon,
        ]
        curves: dict[str, dict[str, Any]] = {}
        for cond in ["id", *pred["ood"]]:
            label = "ID" if cond == "id" else f"OOD sigma={cond}"
            curves[label] = {}
            for m, runs in runs_g.items():
                values = _prediction(runs, cond)
                if not values:
                    continue
                arr = np.asarray(values, dtype=np.float64)
                curves[label][self.label(m)] = arr
                cells = " | ".join(f"{v:.3f}" for v in arr.mean(axis=0))
                lines.append(f"| {self.label(m)} | {label} | {cells} |")
        name = f"kstep-{_graph_dir(self.env, g)}.png"
        fig = plots.kstep_curves(
            curves,
            ylabel="accuracy" if metric == "accuracy" else "log-likelihood",
            title=self.title(g),
            path=self.fig_dir / name,
        )
        return [*lines, "", self.figure(fig, name, f"k-step {_graph_dir(self.env, g)}"), ""]

    def _curves(self, g: str | None) -> list[str]:
        from cdl import plots
        from cdl.eval.runs import read_curves

        histories = {}
        for m in self.order:
            seed_dirs = sorted((self.root / "runs" / _graph_dir(self.env, g) / m).glob("seed*"))
            hist = [h for h in (read_curves(p) for p in seed_dirs) if h]
            if hist and (g, m) in self.results:
                histories[self.label(m)] = hist
        if not histories:
            return []
        name = f"curves-{_graph_dir(self.env, g)}.png"
        fig = plots.learning_curves(histories, title=self.title(g), path=self.fig_dir / name)
        return [self.figure(fig, name, f"learning curves {_graph_dir(self.env, g)}"), ""]

    def notes_section(self) -> list[str]:
        return [
            "",
            "## Notes",
            "",
            "- Graph metrics exclude the diagonal (present for every method by Assumption A3).",
            "- Prediction start states come from the held-out 10% of episodes; "
            f"{self.family.ood_note}.",
            "- The paper reports mean ± std over 3 seeds at its full budget; numbers from a "
            "smaller budget are not comparable to them and say so above.",
        ]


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
    root = Path(root)
    family = _family(env)
    chosen = tuple(graphs) if graphs is not None else tuple(family.variants)
    results = _load_results(root, env, chosen, methods, budget.seeds)
    report = _Report(root, env, family, budget, methods, chosen, results)
    report.fig_dir.mkdir(parents=True, exist_ok=True)
    lines = [
        *report.budget_section(wall_time_s),
        *report.parameter_section(),
        *report.graph_section(),
        *report.prediction_section(),
        *report.notes_section(),
    ]
    path = root / "report.md"
    atomic_write(path, "\n".join(lines) + "\n")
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
    try:
        family = _family(args.env)
        if args.graphs and family.variant_argument is None:
            raise ValueError(f"--graphs: env {args.env!r} has no variants")
        budget = Budget.for_env(
            args.env,
            name,
            steps=args.steps,
            seeds=args.seeds,
            num_transitions=args.num_transitions,
            num_starts=args.num_starts,
        )
    except ValueError as exc:
        raise SystemExit(f"cdl reproduce: {exc}") from exc
    out = args.out or f"reproduce-{args.env}{'' if name == 'standard' else '-' + name}"
    methods = args.methods or METHODS_ORDER
    from cdl.models import METHODS

    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"--methods: unknown methods {unknown} (known: {sorted(METHODS)})")
    _print_parameter_counts(args.env, budget, methods)
    path = reproduce(
        args.env,
        out,
        budget,
        methods=methods,
        graphs=args.graphs or None,
        serial=args.serial,
        address=args.address,
        num_cpus=args.num_cpus,
    )
    print(f"report: {path}")
    return 0


def parameter_counts(env: str, budget: Budget, methods: Sequence[str]) -> dict[str, int]:
    """Trainable parameters of each method's model for ``env`` under ``budget`` (its first
    variant)."""
    from cdl.models import METHODS
    from cdl.models.predictor import num_parameters

    family = _family(env)
    variant = family.variants[0]
    kwargs: dict[str, Any] = {}
    if "num_objects" in family.config_fields:
        kwargs["num_objects"] = budget.num_objects
    if family.variant_argument is not None and variant is not None:
        kwargs[family.variant_argument] = variant
    spec = family.make(1, 0, **kwargs).variables
    counts = {}
    for m in methods:
        cls = METHODS[m]
        cfg = cls.Config.for_env(env, variant).to_dict()
        if m == "gnn":
            cfg.update(budget.gnn)
        counts[m] = num_parameters(cls(spec, cls.Config.from_dict(cfg)))
    return counts


def _print_parameter_counts(env: str, budget: Budget, methods: Sequence[str]) -> None:
    print("parameters per method:")
    for m, count in parameter_counts(env, budget, methods).items():
        print(f"  {METHOD_LABELS.get(m, m):>10}: {count:>10,}")
