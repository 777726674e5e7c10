"""``cdl reproduce tasks``: the paper's downstream-task experiments (Sec. 4.4, 5.3, App. D.4,
Figs. 7, 8, 24) over the dynamics grid of ``cdl reproduce``.

For each environment family with tasks (default: chemical, with its three graphs, and
physical), ``DIR/<family>/`` is that family's dynamics grid, exactly what
``cdl reproduce <family> --out DIR/<family>`` makes with the same budget flags (finished runs
are skipped, so an existing grid is reused). Every trained model of it then learns the family's
first task (chemical Match, physical goal reaching) with :func:`cdl.tasks.learn_task`:
CDL and Reg in their learned abstraction, the dense models (Modular, GNN, Monolithic) in the
full state. Task runs are ``DIR/<family>/tasks/<variant>/<method>/seed<k>/`` (normal
``cdl task`` run directories, checkpointed: an interrupted grid continues exactly where it
stopped, and finished runs are skipped).

``DIR/<family>/tasks.md`` sits beside the dynamics ``report.md``: for each variant the ID and
OOD episode rewards (``eval_episodes`` each, mean and std over seeds) beside the
true-simulator planner's (the ceiling) and random actions' on the same episodes, the share of
the ceiling, OOD over ID, the environment steps to 90% of the final reward, the checks of
the paper's Hypotheses 4 and 5, learning curves with a band over seeds (Figs. 7, 24) and ID vs
OOD bars (Fig. 8). ``DIR/report.md`` gathers the families' task reports.

Budgets (:data:`TASK_BUDGETS`) pair with the dynamics budgets of the same name: ``quick`` (a
smoke test), ``standard`` (a few episode rounds of learning per env) and ``paper`` (Table
10's reward-predictor updates: 300K collider, 1M chain and full, 2M physical, batch 32,
Adam 3e-4).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cdl._io import atomic_json, atomic_write
from cdl._jobs import run_parallel

__all__ = [
    "TASK_BUDGETS",
    "TASK_FAMILIES",
    "TaskBudget",
    "TaskJob",
    "build_task_report",
    "main",
    "reproduce_tasks",
    "run_task_job",
    "task_jobs",
]

TASK_FAMILIES = ("chemical", "physical")
"""The families of the paper's task grid (manipulation's Reach / Lift / Stack use the same loop
through ``cdl task``)."""

DENSE_NOTE = "full state"


@dataclasses.dataclass
class TaskBudget:
    """How long each task run learns and how it is evaluated (``DIR/<family>/tasks.json``
    records it)."""

    name: str
    rounds: int | None
    """Episode rounds of learning (every env runs one episode per round); ``None``: as many
    as the paper's reward-predictor updates (the task's ``paper_updates``) take."""
    num_envs: int
    reward_updates: int
    """Reward-predictor updates per batched environment step."""
    batch_size: int = 32
    lr: float = 3e-4
    eval_episodes: int = 100
    """Episodes of each evaluation, ID and OOD (the paper: 100)."""

    def validate(self) -> None:
        """Raise a ``ValueError`` naming the first invalid number."""
        for key in ("num_envs", "reward_updates", "batch_size", "eval_episodes"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{key} must be an integer >= 1, got {value!r}")
        if self.rounds is not None and (not isinstance(self.rounds, int) or self.rounds < 1):
            raise ValueError(f"rounds must be an integer >= 1, got {self.rounds!r}")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr}")

    def env_steps(self, episode_length: int, paper_updates: int | None) -> int:
        """Batched environment steps of learning on an env with ``episode_length``."""
        if self.rounds is not None:
            return self.rounds * episode_length
        if not paper_updates:
            raise ValueError("the paper budget needs the task's paper_updates (Table 10)")
        return max(1, -(-paper_updates // self.reward_updates))


TASK_BUDGETS = {
    "quick": TaskBudget("quick", rounds=1, num_envs=4, reward_updates=4, eval_episodes=4),
    "standard": TaskBudget(
        "standard", rounds=4, num_envs=16, reward_updates=4, batch_size=64, lr=1e-3
    ),
    "paper": TaskBudget("paper", rounds=None, num_envs=16, reward_updates=16),
}
"""Named task budgets. ``standard``: 4 episode rounds of 16 envs (chemical: 3,200
transitions, 800 reward updates at batch 64 and lr 1e-3), 100 ID and 100 OOD episodes.
``paper``: Table 10's updates at batch 32 and Adam 3e-4 (one update per transition of 16
envs)."""


@dataclasses.dataclass(frozen=True)
class TaskJob:
    """One task run of the grid: the model run it uses and the task config's fields."""

    family: str
    variant: str | None
    method: str
    seed: int
    model_dir: str
    out: str
    budget: dict[str, Any]

    @property
    def label(self) -> str:
        return f"{self.variant or self.family}/{self.method}/seed{self.seed}"


def _variant_dir(family: str, variant: str | None) -> str:
    return variant if variant is not None else family


def task_jobs(
    family: str,
    root: str | os.PathLike[str],
    seeds: int,
    budget: TaskBudget,
    methods: Sequence[str],
    variants: Sequence[str | None],
) -> list[TaskJob]:
    """The task runs over the dynamics grid in ``root`` (``root/runs/<variant>/<method>/``)."""
    base = Path(root)
    jobs = []
    for variant in variants:
        v = _variant_dir(family, variant)
        for seed in range(seeds):
            for method in methods:
                jobs.append(
                    TaskJob(
                        family,
                        variant,
                        method,
                        seed,
                        str(base / "runs" / v / method / f"seed{seed}"),
                        str(base / "tasks" / v / method / f"seed{seed}"),
                        dataclasses.asdict(budget),
                    )
                )
    return jobs


def _task_finished(out: Path) -> bool:
    path = out / "result.json"
    return path.exists() and "evaluation" in json.loads(path.read_text())


def run_task_job(job: TaskJob) -> dict[str, Any]:
    """Learn (or continue) one task run and evaluate it; returns a short summary. Safe to call
    again: a finished run is skipped, an interrupted one continues from its checkpoint."""
    import torch

    from cdl.envs import get_family
    from cdl.tasks.agent import learn_task
    from cdl.tasks.config import TaskConfig
    from cdl.train import TrainConfig, load_run

    torch.set_num_threads(1)
    out = Path(job.out)
    start = time.perf_counter()
    if not _task_finished(out):
        family = get_family(job.family)
        task_name = next(iter(family.tasks))
        task = family.tasks[task_name]
        train_config = TrainConfig.from_run(Path(job.model_dir))
        env = family.make(1, train_config.seed, **train_config.env_arguments())
        length = int(env.episode_length)
        b = TaskBudget(**job.budget)
        model = load_run(Path(job.model_dir))
        learned = model.causal_graph() is not None
        env_steps = b.env_steps(length, task.paper_updates.get(job.variant))
        config = TaskConfig(
            model=job.model_dir,
            task=task_name,
            abstraction="learned" if learned else "full",
            num_envs=b.num_envs,
            env_steps=env_steps,
            reward_updates=b.reward_updates,
            batch_size=b.batch_size,
            lr=b.lr,
            eval_episodes=b.eval_episodes,
            curve_every=length,
            seed=job.seed,
            out=str(out),
            progress=False,
        )
        resume = (out / "task_config.json").exists()
        learn_task(config, resume=resume)
    result = json.loads((out / "result.json").read_text())
    return {"label": job.label, "wall_time_s": time.perf_counter() - start, "result": result}


def reproduce_tasks(
    out: str | os.PathLike[str],
    budget: str = "standard",
    task_budget: TaskBudget | None = None,
    *,
    families: Sequence[str] = TASK_FAMILIES,
    methods: Sequence[str] | None = None,
    graphs: Sequence[str] | None = None,
    steps: int | None = None,
    seeds: int | None = None,
    num_transitions: int | None = None,
    num_starts: int | None = None,
    num_objects: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    serial: bool = False,
    address: str | None = None,
    num_cpus: int | None = None,
) -> Path:
    """Train (or reuse) each family's dynamics grid in ``out/<family>``, learn the task with
    every model and write the reports (module docstring); returns ``out/report.md``.

    ``budget`` names the dynamics budget (:data:`cdl.reproduce.BUDGETS`) and, unless
    ``task_budget`` is given, the task budget (:data:`TASK_BUDGETS`); ``steps``, ``seeds``,
    ``num_transitions``, ``num_starts`` and ``num_objects`` (families with objects) override
    the dynamics budget's numbers as ``cdl reproduce``'s flags do; ``env_kwargs`` are keyword
    arguments of every family's env (e.g. ``{"episode_length": 10}``), for its data and its
    tasks alike."""
    from cdl._jobs import require_ray
    from cdl.envs import get_family
    from cdl.reproduce import METHODS_ORDER, Budget, settings_differ
    from cdl.reproduce import reproduce as reproduce_dynamics

    tb = task_budget if task_budget is not None else dataclasses.replace(TASK_BUDGETS[budget])
    tb.validate()
    methods = tuple(methods or METHODS_ORDER)
    for name in families:
        if not get_family(name).tasks:
            raise ValueError(f"families: env {name!r} has no tasks")
    if not serial:
        require_ray()  # before any data is collected
    root = Path(out)
    sections = []
    for name in families:
        family = get_family(name)
        dyn = Budget.for_env(
            name,
            budget,
            steps=steps,
            seeds=seeds,
            num_transitions=num_transitions,
            num_starts=num_starts,
        )
        if num_objects is not None and "num_objects" in family.config_fields:
            dyn = dataclasses.replace(dyn, num_objects=num_objects)
        if env_kwargs:
            dyn = dataclasses.replace(dyn, train={**dyn.train, "env_kwargs": dict(env_kwargs)})
        variants: tuple[str | None, ...] = family.variants
        if graphs and family.variant_argument is not None:
            unknown = sorted(set(graphs) - set(family.variants))
            if unknown:
                raise ValueError(f"graphs: {unknown} are not variants of {name!r}")
            variants = tuple(g for g in family.variants if g in graphs)
        fam_root = root / name
        fam_root.mkdir(parents=True, exist_ok=True)
        record = {"task_budget": dataclasses.asdict(tb), "dynamics_budget": dyn.to_dict()}
        record_path = fam_root / "tasks.json"
        if record_path.exists() and settings_differ(json.loads(record_path.read_text()), record):
            raise ValueError(
                f"{record_path} records a task grid with other settings: use another --out "
                "or the same budget flags to continue it"
            )
        print(f"{name}: dynamics grid in {fam_root}", flush=True)
        reproduce_dynamics(
            name,
            fam_root,
            dyn,
            methods=methods,
            graphs=variants,
            serial=serial,
            address=address,
            num_cpus=num_cpus,
        )
        atomic_json(record_path, record)
        jobs = task_jobs(name, fam_root, dyn.seeds, tb, methods, variants)
        todo = [j for j in jobs if not _task_finished(Path(j.out))]
        print(f"{name}: {len(jobs)} task runs, {len(jobs) - len(todo)} already finished")
        started = time.perf_counter()
        failures = run_parallel(
            run_task_job, todo, serial=serial, address=address, num_cpus=num_cpus
        )
        elapsed = time.perf_counter() - started
        path = build_task_report(
            fam_root, name, tb, dyn.seeds, methods, variants, elapsed if todo else None
        )
        if failures:
            raise RuntimeError(
                f"{len(failures)} task run(s) failed (the report at {path} covers the others; "
                "rerun to retry them):\n" + "\n".join(failures)
            )
        sections.append((name, path))
    lines = ["# Downstream tasks (Sec. 4.4, 5.3, App. D.4)", ""]
    for name, path in sections:
        text = path.read_text().split("\n", 1)[1]  # without the family's title line
        text = text.replace("](figures/", f"]({name}/figures/")
        text = text.replace("](report.md)", f"]({name}/report.md)").replace("\n## ", "\n### ")
        lines += [f"## {get_family(name).heading}", "", text]
    report = root / "report.md"
    atomic_write(report, "\n".join(lines) + "\n")
    return report


# ------------------------------------------------------------------------------------ report
def _ms(values: Sequence[float], digits: int = 2) -> str:
    if not len(values):
        return "-"
    arr = np.asarray(values, dtype=np.float64)
    return f"{arr.mean():.{digits}f} ± {arr.std():.{digits}f}"


def steps_to_fraction(curve: Sequence[dict[str, float]], fraction: float = 0.9) -> float | None:
    """The environment steps at the first curve point whose episode reward reaches
    ``fraction`` of the final point's (None without a point); on a reward that starts at or
    above its final value this is the first point."""
    points = [p for p in curve if "episode_reward" in p]
    if not points:
        return None
    final = points[-1]["episode_reward"]
    for p in points:
        if p["episode_reward"] >= fraction * final:
            return float(p["env_steps"])
    return float(points[-1]["env_steps"])  # unreachable: the final point qualifies


def _load(root: Path, family: str, variant: str | None, method: str, seeds: int) -> list[dict]:
    out = []
    for seed in range(seeds):
        path = root / "tasks" / _variant_dir(family, variant) / method / f"seed{seed}"
        if _task_finished(path):
            out.append(json.loads((path / "result.json").read_text()))
    return out


def _evaluation(results: list[dict], cond: str, who: str) -> list[float]:
    return [r["evaluation"][cond][who]["mean"] for r in results if who in r["evaluation"][cond]]


def _one_per_seed(results: list[dict]) -> list[dict]:
    """One run per seed: the ceiling's and random actions' episodes are the same for every
    method of a seed (same mechanism, same episode seeds), so they count once."""
    seen: dict[int, dict] = {}
    for r in results:
        seen.setdefault(int(r["config"]["seed"]), r)
    return [seen[k] for k in sorted(seen)]


def _still_rising(curves: list[list[dict[str, float]]], tolerance: float = 0.05) -> bool:
    """Whether any curve's last point lies more than ``tolerance`` above the point before."""
    for curve in curves:
        points = [p["episode_reward"] for p in curve if "episode_reward" in p]
        if len(points) >= 2 and points[-1] > points[-2] + tolerance * abs(points[-2]):
            return True
    return False


def build_task_report(
    root: Path,
    family: str,
    budget: TaskBudget,
    seeds: int,
    methods: Sequence[str],
    variants: Sequence[str | None],
    wall_time_s: float | None = None,
) -> Path:
    """``root/tasks.md`` and ``root/figures/tasks-*.png`` from the finished task runs."""
    from matplotlib import pyplot as plt

    from cdl.envs import get_family
    from cdl.plots import prediction_bars, task_curves
    from cdl.reproduce import METHOD_LABELS

    fam = get_family(family)
    task = fam.tasks[next(iter(fam.tasks))]
    has_ood = bool(task.ood_reset)
    figures = root / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    rounds = (
        "the paper's updates"
        if budget.rounds is None
        else f"{budget.rounds} episode round{'s' if budget.rounds > 1 else ''}"
    )
    lines = [
        f"# Downstream task: {fam.heading}, {task.name}",
        "",
        f"`cdl reproduce tasks --budget {budget.name}`: {task.description}. Each trained "
        f"model of the dynamics grid ([report.md](report.md)) is frozen; a reward predictor "
        "of the state each step leads to (observed in learning, the model's prediction in "
        f"planning) learns online over {rounds} of {budget.num_envs} envs ({budget.reward_updates} "
        f"updates per step, batch {budget.batch_size}, Adam {budget.lr:g}) while the CEM of "
        f"Table 10 plans with both; then {budget.eval_episodes} ID episodes"
        + (" and as many OOD ones" if has_ood else "")
        + ", without exploration. CDL and Reg plan in their learned abstraction, the dense "
        "models in the full state. The ceiling is the true-simulator planner, on the same "
        "episodes. Mean ± std over seeds.",
        "",
    ]
    if wall_time_s is not None:
        lines += [f"Wall time of the task runs of this invocation: {wall_time_s / 60:.1f} min.", ""]
    for variant in variants:
        v = _variant_dir(family, variant)
        results = {m: _load(root, family, variant, m, seeds) for m in methods}
        done = {m: r for m, r in results.items() if r}
        lines += [f"## {v}", ""]
        if not done:
            lines += ["No finished task run.", ""]
            continue
        any_runs = _one_per_seed([r for rs in done.values() for r in rs])
        ceiling_id = _evaluation(any_runs, "id", "ceiling")
        random_id = _evaluation(any_runs, "id", "random")
        head = "| method | seeds | state variables | ID reward | share of the ceiling (ID) |"
        rule = "| --- | ---: | ---: | ---: | ---: |"
        if has_ood:
            head += " OOD reward | OOD / ID |"
            rule += " ---: | ---: |"
        head += " env steps to 90% of final | learning time (s) |"
        rule += " ---: | ---: |"
        lines += [head, rule]
        summary: dict[str, dict[str, float]] = {}
        for m, rs in done.items():
            idr = _evaluation(rs, "id", "agent")
            ceil = _evaluation(rs, "id", "ceiling")
            share = [a / c for a, c in zip(idr, ceil, strict=False) if c]
            kept = [len(r["kept"]) for r in rs]
            steps90 = [s for s in (steps_to_fraction(r["curve"]) for r in rs) if s is not None]
            row = (
                f"| {METHOD_LABELS.get(m, m)} | {len(rs)} | "
                f"{np.mean(kept):.1f} of {len(rs[0]['variables'])} | {_ms(idr)} | "
                f"{_ms(share)} |"
            )
            summary[m] = {
                "id": float(np.mean(idr)),
                "share": float(np.mean(share)) if share else float("nan"),
                "steps90": float(np.mean(steps90)) if steps90 else float("nan"),
            }
            if has_ood:
                oodr = _evaluation(rs, "ood", "agent")
                ratio = [o / i for o, i in zip(oodr, idr, strict=True) if i]
                row += f" {_ms(oodr)} | {_ms(ratio)} |"
                summary[m]["ood"] = float(np.mean(oodr))
                summary[m]["ratio"] = float(np.mean(ratio)) if ratio else float("nan")
            row += f" {_ms(steps90, 0)} | {_ms([r['learn_time_s'] for r in rs], 0)} |"
            lines.append(row)
        refs = f"| true-simulator planner (ceiling) | | | {_ms(ceiling_id)} | 1 |"
        random_share = [r / c for r, c in zip(random_id, ceiling_id, strict=False) if c]
        rand = f"| random actions | | | {_ms(random_id)} | {_ms(random_share)} |"
        if has_ood:
            refs += f" {_ms(_evaluation(any_runs, 'ood', 'ceiling'))} | |"
            rand += f" {_ms(_evaluation(any_runs, 'ood', 'random'))} | |"
        lines += [refs + " | |", rand + " | |", ""]
        lines += _true_reward_table(done, has_ood)
        lines += _hypotheses(summary, has_ood)
        if _still_rising([r["curve"] for rs in done.values() for r in rs]):
            lines += [
                "The learning curves still rise at their last point (by more than 5%): the "
                "budget ends before the rewards converge, so the final rewards and the steps to "
                "90% of them describe this budget, not the converged agents. The steps are read "
                "at the curve's points, one per episode round.",
                "",
            ]
        curves = {
            METHOD_LABELS.get(m, m): [
                (
                    [p["env_steps"] for p in r["curve"] if "episode_reward" in p],
                    [p["episode_reward"] for p in r["curve"] if "episode_reward" in p],
                )
                for r in rs
            ]
            for m, rs in done.items()
        }
        references = {}
        if ceiling_id:
            references["ceiling (ID)"] = float(np.mean(ceiling_id))
        if random_id:
            references["random (ID)"] = float(np.mean(random_id))
        fig = task_curves(
            curves,
            references=references,
            title=f"{fam.heading} {v}: {task.name}",
            path=figures / f"tasks-curves-{v}.png",
        )
        plt.close(fig)
        lines.append(f"![learning curves](figures/tasks-curves-{v}.png)")
        conds = ("id", "ood") if has_ood else ("id",)
        ceiling = {c.upper(): _evaluation(any_runs, c, "ceiling") for c in conds}
        for key, name, what in (
            (
                "agent",
                "tasks-rewards",
                "ID and OOD episode rewards" if has_ood else "ID episode rewards",
            ),
            ("true_reward", "tasks-true-reward", "each model with the true reward"),
        ):
            bars = {
                METHOD_LABELS.get(m, m): {c.upper(): _evaluation(rs, c, key) for c in conds}
                for m, rs in done.items()
                if _evaluation(rs, "id", key)
            }
            if not bars:
                continue
            bars["ceiling"] = ceiling
            title = f"{fam.heading} {v}: " + (task.name if key == "agent" else what)
            path = figures / f"{name}-{v}.png"
            plt.close(prediction_bars(bars, ylabel="episode reward", title=title, path=path))
            lines.append(f"![{what}](figures/{path.name})")
        lines.append("")
    path = root / "tasks.md"
    atomic_write(path, "\n".join(lines) + "\n")
    return path


def _true_reward_table(done: dict[str, list[dict]], has_ood: bool) -> list[str]:
    """Each agent beside the same model and planner with the task's true reward: the part of
    the gap to the ceiling that the reward predictor leaves, and the part the model does."""
    from cdl.reproduce import METHOD_LABELS

    rows = {m: rs for m, rs in done.items() if _evaluation(rs, "id", "true_reward")}
    if not rows:
        return []
    conds = ("id", "ood") if has_ood else ("id",)
    head = "| method |" + "".join(
        f" {c.upper()}: agent | {c.upper()}: its model with the true reward |" for c in conds
    )
    lines = [
        "The same frozen model and CEM with the task's true reward in place of the learned "
        "predictor (on the same episodes): what a perfect reward predictor would reach with "
        "each model. The gap between the two columns is the reward predictor's; the gap "
        "between the second and the ceiling is the dynamics model's.",
        "",
        head,
        "| --- |" + " ---: | ---: |" * len(conds),
    ]
    for m, rs in rows.items():
        cells = "".join(
            f" {_ms(_evaluation(rs, c, 'agent'))} | {_ms(_evaluation(rs, c, 'true_reward'))} |"
            for c in conds
        )
        lines.append(f"| {METHOD_LABELS.get(m, m)} |{cells}")
    return [*lines, ""]


def _hypotheses(summary: dict[str, dict[str, float]], has_ood: bool) -> list[str]:
    """The issue's task targets (the paper's Hypotheses 4 and 5), as measured."""
    if "cdl" not in summary:
        return []
    cdl = summary["cdl"]
    dense = {m: s for m, s in summary.items() if m in ("modular", "gnn", "mlp")}
    lines = [
        "Checks (CDL; the paper's Hypotheses 4 and 5):",
        "",
        f"- at least 90% of the ceiling's ID reward: {_yes(cdl['share'] >= 0.9)} "
        f"({cdl['share']:.1%})",
    ]
    if has_ood:
        lines.append(
            f"- OOD reward at least 95% of its ID reward: {_yes(cdl['ratio'] >= 0.95)} "
            f"({cdl['ratio']:.1%})"
        )
        if dense:
            best = max(dense, key=lambda m: dense[m]["ood"])
            lines.append(
                f"- OOD reward above every dense model's: {_yes(cdl['ood'] > dense[best]['ood'])}"
                f" ({cdl['ood']:.2f}; best dense {best} {dense[best]['ood']:.2f})"
            )
    if dense:
        fewer = all(cdl["steps90"] < s["steps90"] for s in dense.values())
        text = ", ".join(f"{m} {s['steps90']:.0f}" for m, s in dense.items())
        lines.append(
            f"- 90% of its final reward in fewer env steps than the dense models: {_yes(fewer)} "
            f"({cdl['steps90']:.0f}; {text})"
        )
    return [*lines, ""]


def _yes(flag: bool) -> str:
    return "yes" if flag else "**no**"


def main(args: Any) -> int:
    """``cdl reproduce tasks`` (flags of ``cdl reproduce``, and ``--families``,
    ``--task-rounds``, ``--eval-episodes``)."""
    name = "quick" if args.quick else args.budget
    tb = dataclasses.replace(TASK_BUDGETS[name])
    for flag, key in (("task_rounds", "rounds"), ("eval_episodes", "eval_episodes")):
        value = getattr(args, flag)
        if value is not None:
            if value < 1:
                raise ValueError(f"--{flag.replace('_', '-')} must be >= 1, got {value}")
            setattr(tb, key, value)
    families = tuple(args.families or TASK_FAMILIES)
    out = args.out or f"reproduce-tasks{'' if name == 'standard' else '-' + name}"
    start = time.perf_counter()
    path = reproduce_tasks(
        out,
        name,
        tb,
        families=families,
        methods=args.methods,
        graphs=args.graphs,
        steps=args.steps,
        seeds=args.seeds,
        num_transitions=args.num_transitions,
        num_starts=args.num_starts,
        serial=args.serial,
        address=args.address,
        num_cpus=args.num_cpus,
    )
    print(f"report: {path} ({time.perf_counter() - start:.0f} s)")
    return 0
