"""The manipulation family's record in the environment registry: the paper's settings for it.

This module does not import robosuite: the env is imported when it is first built."""

from __future__ import annotations

import os
from typing import Any

from cdl.envs.registry import EnvFamily, PaperMetrics, PredictionProtocol, TaskSpec, TrueReward
from cdl.spec import VariableSpec

__all__ = ["FAMILY", "TASKS"]

_ARCHITECTURE: dict[str, Any] = {
    "feature_dim": 128,
    "predictor_hidden": (128, 64),
    "residual": True,
}
"""CDL's (and so Reg's and Modular's) network on manipulation (App. C.2, Table 4)."""


def _make(num_envs: int, seed: int, **kwargs: Any) -> Any:
    from cdl.envs.manipulation.env import ManipulationEnv

    return ManipulationEnv(num_envs, seed=seed, **kwargs)


def _model_defaults(method: str, variant: str | None) -> dict[str, Any]:
    if method == "cdl":
        return {**_ARCHITECTURE, "threshold": 0.002}
    if method == "modular":
        return dict(_ARCHITECTURE)
    if method == "reg":
        return {**_ARCHITECTURE, "penalty": 0.001, "penalty_start": 750_000}
    if method == "mlp":
        return {"hidden": (512, 512, 512), "residual": True}
    if method == "gnn":
        return {"residual": True}
    return {}


def _collect(out_dir: str, transitions: int, seed: int) -> None:
    """A ``cdl reproduce`` dataset: Uniform skill-policy transitions from robosuite worker
    processes, one per core (the data do not depend on the worker count)."""
    from cdl.envs.manipulation.collect import collect

    collect(out_dir, transitions, workers=os.cpu_count() or 1, seed=seed, progress=False)


PAPER_RESULTS: dict[tuple[str | None, str], PaperMetrics] = {
    # CDL: Table 1 and App. Table 9's PredDiff row (the paper's CDL, 1.8M transitions) at the
    # best-F1 threshold: accuracy, recall, precision, F1, ROC AUC, without a spread. Reg: its
    # Table 1 accuracy only.
    (None, "cdl"): {
        "accuracy": (0.902, None),
        "recall": (0.612, None),
        "precision": (0.980, None),
        "f1": (0.754, None),
        "roc_auc": (0.805, None),
    },
    (None, "reg"): {"accuracy": (0.844, None)},
}


def _protocol(spec: VariableSpec) -> PredictionProtocol:
    """Markers (variables named ``mkr*``) perturbed with sigma = 1, the other variables scored
    by log-likelihood."""
    d = len(spec)
    perturbed = tuple(i for i in range(d) if spec[i].name.startswith("mkr"))
    if not perturbed:
        raise ValueError(
            f"manipulation spec has no marker variables (names starting with 'mkr'): {spec.names}"
        )
    scored = tuple(i for i in range(d) if i not in perturbed)
    return PredictionProtocol(scored, "log_likelihood", perturbed, (1.0,), 1.0)


def _true_reward(name: str) -> Any:
    def make(env: Any) -> TrueReward:
        from cdl.envs.manipulation.tasks import READS, torch_reward

        return READS[name], lambda x, goal: torch_reward(name, x, goal.to(x.dtype))

    return make


def _scripted(name: str) -> Any:
    def make(env: Any) -> Any:
        from cdl.envs.manipulation.tasks import ScriptedTaskPolicy

        return ScriptedTaskPolicy(name, env.num_envs).act

    return make


def _task(name: str, description: str, hidden: tuple[int, ...]) -> TaskSpec:
    return TaskSpec(
        name=name,
        description=description,
        reward_scale=lambda env: 1.0,
        goal_classes=lambda env: (0, 0, 0),
        reward_hidden=hidden,
        # OOD episodes: the markers from N(0, 1), as in the prediction protocol.
        ood_reset={"ood_marker_std": 1.0},
        env_kwargs={"task": name},
        true_reward=_true_reward(name),
        scripted=_scripted(name),
    )


TASKS = {
    "reach": _task("reach", "Reach (App. D.4): 1 - tanh(10 * L1(eef, goal))", (128, 64)),
    "lift": _task("lift", "Lift (App. D.4): grasp mov and carry it to the goal", (64, 64, 64)),
    "stack": _task("stack", "Stack (App. D.4): put mov on top of unm", (64, 64, 64)),
    "push": _task(
        "push", "Push: 1 - tanh(10 * L1(mov, goal)), the goal on the table", (64, 64, 64)
    ),
}
"""The manipulation tasks of :mod:`cdl.envs.manipulation.tasks` (the table-top scene has the
same): reward predictors of Table 10 (Reach [128, 64], Lift and Stack [64, 64, 64]), the true
reward in torch and the scripted skill policy as references."""


FAMILY = EnvFamily(
    name="manipulation",
    make=_make,
    default_policy="uniform",
    default_transitions=28_800_000,
    requires_data="env='manipulation' trains on a collected dataset: run `cdl collect "
    "manipulation --transitions N --workers W --out DIR` first and pass data=DIR (--data DIR)",
    model_defaults=_model_defaults,
    prediction_protocol=_protocol,
    ood_note="OOD start states replace the markers by N(0, sigma^2) draws, the other variables "
    "are scored",
    gym_id="cdl/Manipulation-v0",
    # `cdl reproduce manipulation`: the paper's 1.8M updates and 1.8M transitions (App. Table
    # 9's dataset); the standard budget is sized for a few hours of a 2-core machine.
    paper_steps=1_800_000,
    standard_steps=5_000,
    standard_transitions=100_000,
    paper_transitions=1_800_000,
    collect_dataset=_collect,
    paper_results=PAPER_RESULTS,
    # Table 10: L = 1, J = 128, K = 32, N = 10; exploration noise 0.03.
    planner={"horizon": 1, "candidates": 128, "elites": 32, "iterations": 10, "noise_std": 0.03},
    tasks=TASKS,
)
