"""``cdl reproduce policies``: the paper's collection-policy comparison (Sec. 4.3, App. Table 9,
Figs. 22 - 23) on chemical.

For each policy (PredDiff, Uniform, Curiosity) and seed, the joint loop
(:func:`cdl.policies.joint.collect_jointly`) collects the same number of transitions into
``DIR/collect/<policy>/seed<k>/``; then a fresh CDL is trained on each dataset with
:func:`cdl.train.train` (``DIR/train/<policy>/seed<k>/``, a normal run directory), so the graphs
differ only by the data. Seed ``k`` fixes the env's mechanism (its CPTs) for all three policies.
``DIR/report.md`` has every graph metric (accuracy, precision, recall, F1 at CDL's threshold and
at the best-F1 threshold, ROC AUC; :func:`cdl.eval.metrics.score_metrics`), mean and std over
seeds, the choice shares of :mod:`cdl.policies.procrastination`, the phase timings of the
collection (the policy's overhead), and one heatmap per policy (``DIR/figures/<policy>.png``).

Finished collections and trainings are skipped, interrupted ones resumed, so rerunning the
command continues. Jobs run on Ray (one CPU each) or in-process with ``serial``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from cdl._io import atomic_json, atomic_write
from cdl._jobs import run_parallel

__all__ = ["POLICY_BUDGETS", "PolicyBudget", "compare_policies", "main"]

LABELS = {"preddiff": "PredDiff", "uniform": "Uniform", "curiosity": "Curiosity"}
ORDER = ("preddiff", "uniform", "curiosity")


@dataclasses.dataclass
class PolicyBudget:
    """The comparison's budget (``DIR/grid.json`` records it)."""

    name: str
    transitions: int
    updates_per_iteration: int
    steps: int
    seeds: int
    graph: str = "full"
    num_objects: int = 10
    num_envs: int = 4
    """Envs of the joint loop: one PPO update per ``num_envs`` episodes (4: every 200
    transitions, near the release's 250-step trajectories per update)."""

    def validate(self) -> None:
        """Raise a ValueError naming the first number below 1."""
        keys = ("transitions", "updates_per_iteration", "steps", "seeds", "num_objects", "num_envs")
        for key in keys:
            if int(getattr(self, key)) < 1:
                raise ValueError(f"{key} must be >= 1, got {getattr(self, key)}")


POLICY_BUDGETS = {
    "quick": PolicyBudget("quick", 1_600, 25, 300, 1),
    "standard": PolicyBudget("standard", 8_000, 25, 1_000, 3),
    "paper": PolicyBudget("paper", 100_000, 25, 500_000, 3),
}
"""Named budgets: ``quick`` (a smoke test), ``standard`` (8,000 transitions per policy and seed:
40 PPO updates; 1,000 training updates at ``cdl train --fast`` settings; what fits a few hours
of a shared 2-core machine), ``paper`` (chemical's 100K transitions and 500K updates at the
paper's settings). The joint loop makes 25 CDL updates per iteration of 4 episodes (one per 8
transitions; the release makes one per step of 16 envs)."""

JOINT_TRAIN: dict[str, Any] = {"batch_size": 128, "lr": 1e-3, "eval_every": 5, "eval_batch": 128}
"""CDL settings inside the joint loop (short runs: larger batches, a constant learning rate)."""


def _dirs(root: Path, policy: str, seed: int) -> tuple[Path, Path]:
    return root / "collect" / policy / f"seed{seed}", root / "train" / policy / f"seed{seed}"


def run_pair(root: str, policy: str, seed: int, budget: dict[str, Any]) -> dict[str, Any]:
    """Collect with ``policy`` and train CDL on the data (each skipped if finished); returns
    the training's ``result.json`` metrics."""
    import torch

    from cdl.policies.joint import CollectConfig, collect_jointly
    from cdl.train import FAST_SETTINGS, TrainConfig, train

    torch.set_num_threads(1)
    b = PolicyBudget(**budget)
    collect_dir, train_dir = _dirs(Path(root), policy, seed)
    env: dict[str, Any] = {
        "env": "chemical",
        "graph": b.graph,
        "num_objects": b.num_objects,
        "seed": seed,
    }
    if not (collect_dir / "result.json").exists():
        joint = TrainConfig(**env, horizon=1, model={"ema_discount": 0.95}, **JOINT_TRAIN)
        config = CollectConfig(
            train=joint,
            policy=policy,
            transitions=b.transitions,
            updates_per_iteration=b.updates_per_iteration,
            num_envs=b.num_envs,
            progress=False,
        )
        collect_jointly(config, collect_dir)
    if not (train_dir / "result.json").exists():
        settings: dict[str, Any] = FAST_SETTINGS if b.name != "paper" else {}
        config_t = TrainConfig(
            **env,
            **settings,
            data=str(collect_dir / "data"),
            steps=b.steps,
            out=str(train_dir),
            progress=False,
        )
        train(config_t, resume=(train_dir / "checkpoint").exists())
    return json.loads((train_dir / "result.json").read_text())["metrics"]


@dataclasses.dataclass(frozen=True)
class PairJob:
    """One (policy, seed) run of the comparison, as the grid's job runner takes it."""

    root: str
    policy: str
    seed: int
    budget: dict[str, Any]

    @property
    def label(self) -> str:
        return f"{self.policy}/seed{self.seed}"


def run_pair_job(job: PairJob) -> dict[str, Any]:
    """:func:`run_pair` for one job; returns its metrics and wall time."""
    start = time.perf_counter()
    metrics = run_pair(job.root, job.policy, job.seed, job.budget)
    return {"metrics": metrics, "wall_time_s": time.perf_counter() - start}


def compare_policies(
    out: str | os.PathLike[str],
    budget: PolicyBudget,
    *,
    policies: tuple[str, ...] = ORDER,
    serial: bool = False,
    num_cpus: int | None = None,
) -> Path:
    """Run (or continue) the comparison and write ``out/report.md``; returns its path."""
    budget.validate()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    grid = {"comparison": "policies", "budget": dataclasses.asdict(budget)}
    grid_path = root / "grid.json"
    if grid_path.exists() and json.loads(grid_path.read_text()) != grid:
        raise ValueError(f"{root} holds a comparison with another budget; use another --out")
    atomic_json(grid_path, grid)
    jobs = [(p, s) for s in range(budget.seeds) for p in policies]
    todo = [(p, s) for p, s in jobs if not (_dirs(root, p, s)[1] / "result.json").exists()]
    print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already finished", flush=True)
    args = dataclasses.asdict(budget)
    pair_jobs = [PairJob(str(root), p, s, args) for p, s in todo]
    failures = run_parallel(run_pair_job, pair_jobs, serial=serial, num_cpus=num_cpus)
    path = build_report(root, budget, policies)
    if failures:
        raise RuntimeError(f"{len(failures)} run(s) failed:\n" + "\n".join(failures))
    return path


def _ms(values: list[float], digits: int = 3) -> str:
    if not values:
        return "-"
    arr = np.asarray(values, dtype=np.float64)
    return f"{arr.mean():.{digits}f} ± {arr.std():.{digits}f}"


METRIC_ROWS = (
    ("accuracy", "accuracy"),
    ("precision", "precision"),
    ("recall", "recall"),
    ("F1", "f1"),
    ("ROC AUC", "roc_auc"),
    ("accuracy (best-F1 threshold)", "best_accuracy"),
    ("F1 (best-F1 threshold)", "best_f1"),
)


def build_report(root: Path, budget: PolicyBudget, policies: tuple[str, ...] = ORDER) -> Path:
    """``root/report.md`` and ``root/figures/<policy>.png`` from the finished runs."""
    from matplotlib import pyplot as plt

    from cdl.plots import graph_heatmap

    trained: dict[str, list[dict[str, Any]]] = {p: [] for p in policies}
    collected: dict[str, list[dict[str, Any]]] = {p: [] for p in policies}
    for p in policies:
        for s in range(budget.seeds):
            cdir, tdir = _dirs(root, p, s)
            if (tdir / "result.json").exists() and (cdir / "result.json").exists():
                trained[p].append(json.loads((tdir / "result.json").read_text()))
                collected[p].append(json.loads((cdir / "result.json").read_text()))
    head = "| metric | " + " | ".join(LABELS[p] for p in policies) + " |"
    rule = "| --- |" + " --- |" * len(policies)
    lines = [
        "# Collection policies on chemical",
        "",
        f"`cdl reproduce policies --budget {budget.name}`: chemical {budget.graph}"
        f"{budget.num_objects}, {budget.transitions:,} transitions per policy and seed "
        f"(joint loop: {budget.updates_per_iteration} CDL updates and one PPO update per "
        f"{budget.num_envs} episodes), then a "
        f"fresh CDL trained for {budget.steps:,} updates on each dataset; mean ± std over "
        f"seeds ({', '.join(f'{LABELS[p]} {len(trained[p])}' for p in policies)}).",
        "",
        "## Graph metrics (App. D.2.1; off-diagonal entries)",
        "",
        head,
        rule,
    ]
    for label, key in METRIC_ROWS:
        cells = [_ms([r["metrics"][key] for r in trained[p]]) for p in policies]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## What the policies spend their steps on (procrastination, Sec. 5.2.3)",
        "",
        "Share of interventions on the most chosen object (uniform: 1/N), the object choices' "
        "entropy over log N, and the mean number of descendants of the intervened object over "
        "the largest (interventions on objects with many descendants are the most stochastic).",
        "",
        head,
        rule,
    ]
    for label, key in (
        ("top object share", "top_share"),
        ("object entropy", "entropy"),
        ("descendant share", "descendant_share"),
    ):
        cells = [_ms([c["choices"][key] for c in collected[p]]) for p in policies]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Collection cost (seconds per run, one CPU)",
        "",
        "Phases of the joint loop: env steps, the policy's action sampling, CDL updates, the "
        "intrinsic reward (computed and logged for Uniform too), the PPO update. The policy's "
        "overhead is the policy, reward and PPO phases over the run's total.",
        "",
        head,
        rule,
    ]
    phases = ("env", "policy", "cdl", "reward", "ppo")
    for phase in phases:
        cells = [_ms([c["timing_s"][phase] for c in collected[p]], 2) for p in policies]
        lines.append(f"| {phase} | " + " | ".join(cells) + " |")
    share = []
    for p in policies:
        values = [
            (c["timing_s"]["policy"] + c["timing_s"]["reward"] + c["timing_s"]["ppo"])
            / sum(c["timing_s"][k] for k in phases)
            for c in collected[p]
        ]
        share.append(_ms(values))
    lines.append("| policy + reward + PPO share | " + " | ".join(share) + " |")
    figures = root / "figures"
    figures.mkdir(exist_ok=True)
    lines += ["", "## Learned graphs", ""]
    for p in policies:
        if not trained[p]:
            continue
        first = trained[p][0]
        fig = graph_heatmap(
            [np.asarray(r["scores"]) for r in trained[p]],
            np.asarray(first["ground_truth"], dtype=bool),
            threshold=[float(r["threshold"]) for r in trained[p]],
            names=list(first["variables"]),
            title=f"CDL on data collected by {LABELS[p]}",
            path=figures / f"{p}.png",
        )
        plt.close(fig)
        lines.append(f"![{LABELS[p]}](figures/{p}.png)")
    path = root / "report.md"
    atomic_write(path, "\n".join(lines) + "\n")
    return path


def main(args: Any) -> int:
    """``cdl reproduce policies`` (flags of ``cdl reproduce``: ``--budget``/``--quick``,
    ``--seeds``, ``--num-transitions``, ``--steps``, ``--out``, ``--serial``, ``--num-cpus``)."""
    name = "quick" if args.quick else args.budget
    budget = dataclasses.replace(POLICY_BUDGETS[name])
    for flag, key in (("seeds", "seeds"), ("num_transitions", "transitions"), ("steps", "steps")):
        value = getattr(args, flag, None)
        if value is not None:
            if value < 1:
                raise SystemExit(
                    f"cdl reproduce policies: --{flag.replace('_', '-')} must be >= 1, got {value}"
                )
            setattr(budget, key, value)
    out = args.out or f"reproduce-policies{'' if name == 'standard' else '-' + name}"
    start = time.perf_counter()
    path = compare_policies(out, budget, serial=args.serial, num_cpus=args.num_cpus)
    print(f"report: {path} ({time.perf_counter() - start:.0f} s)")
    return 0
