"""The manipulation family's record in the environment registry: the paper's settings for it.

This module does not import robosuite: the env is imported when it is first built."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from cdl.envs.registry import (
    EnvFamily,
    OODSetting,
    PaperMetrics,
    PredictionProtocol,
    TaskSpec,
    TrueReward,
)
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


CONTACT_REACH = 0.15
"""Metres around the end-effector (fingers included) and ``mov`` within which ``rand`` could be
touched: a generous bound of the gripper's and a cube's extent."""


def out_of_reach(horizon: int) -> float:
    """The horizontal distance from the end-effector and ``mov`` beyond which ``rand`` cannot
    be touched within ``horizon`` steps: ``CONTACT_REACH`` plus the most the end-effector moves
    (``sqrt(2) * MAX_DISPLACEMENT`` per step; ``mov`` moves only with it)."""
    from cdl.envs.manipulation.layout import MAX_DISPLACEMENT

    return CONTACT_REACH + float(np.sqrt(2.0)) * MAX_DISPLACEMENT * horizon


def _far(points: Any, obs: Any, radius: float) -> Any:
    eef, mov = obs[:, 0:2], obs[:, 5:7]
    d_eef = np.linalg.norm(points - eef, axis=1)
    return (d_eef >= radius) & (np.linalg.norm(points - mov, axis=1) >= radius)


def _rand_select(obs: Any, horizon: int) -> Any:
    """Start states whose recorded ``rand`` is out of reach for the whole horizon."""
    return _far(np.asarray(obs)[:, 11:13], np.asarray(obs), out_of_reach(horizon))


def _rand_draw(obs: Any, horizon: int, rng: np.random.Generator) -> Any:
    """``rand``'s ``x, y`` from ``N(0, 1)``, redrawn until outside its range and out of reach."""
    from cdl.envs.manipulation.layout import OBJECT_HIGH

    obs = np.asarray(obs)
    radius = out_of_reach(horizon)
    out = np.zeros((len(obs), 2))
    todo = np.ones(len(obs), dtype=bool)
    while todo.any():
        draw = rng.normal(0.0, 1.0, size=(int(todo.sum()), 2))
        outside = (np.abs(draw) > OBJECT_HIGH).any(axis=1)
        ok = outside & _far(draw, obs[todo], radius)
        index = np.flatnonzero(todo)[ok]
        out[index] = draw[ok]
        todo[index] = False
    return out.astype(np.float32)


def _protocol(spec: VariableSpec) -> PredictionProtocol:
    """Markers (variables named ``mkr*``) perturbed with sigma = 1, the other variables scored
    by log-likelihood; a second setting moves ``rand`` out of its range and out of reach."""
    d = len(spec)
    perturbed = tuple(i for i in range(d) if spec[i].name.startswith("mkr"))
    if not perturbed:
        raise ValueError(
            f"manipulation spec has no marker variables (names starting with 'mkr'): {spec.names}"
        )
    scored = tuple(i for i in range(d) if i not in perturbed)
    settings: tuple[OODSetting, ...] = ()
    if spec.names[11:13] == ("rand_x", "rand_y"):
        rand = OODSetting(
            name="rand",
            description="rand's x, y from N(0, 1), outside its range and out of reach of the "
            "end-effector and mov, on the start states where the recorded rand is out of reach "
            "too (the scored successors do not depend on where it is)",
            perturbed=(11, 12),
            scored=tuple(i for i in range(d) if i not in (11, 12)),
            select=_rand_select,
            draw=_rand_draw,
        )
        settings = (rand,)
    return PredictionProtocol(scored, "log_likelihood", perturbed, (1.0,), 1.0, settings)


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


def _task(
    name: str,
    description: str,
    hidden: tuple[int, ...],
    activations: tuple[str, ...] | None = None,
) -> TaskSpec:
    return TaskSpec(
        name=name,
        description=description,
        reward_scale=lambda env: 1.0,
        goal_classes=lambda env: (0, 0, 0),
        reward_hidden=hidden,
        reward_activations=activations,
        # OOD episodes: the markers from N(0, 1), as in the prediction protocol.
        ood_reset={"ood_marker_std": 1.0},
        env_kwargs={"task": name},
        true_reward=_true_reward(name),
        scripted=_scripted(name),
    )


TASKS = {
    "reach": _task(
        "reach", "Reach (App. D.4): 1 - tanh(10 * L1(eef, goal))", (128, 64), ("relu", "tanh")
    ),
    "lift": _task("lift", "Lift (App. D.4): grasp mov and carry it to the goal", (64, 64, 64)),
    "stack": _task("stack", "Stack (App. D.4): put mov on top of unm", (64, 64, 64)),
    "push": _task(
        "push", "Push: 1 - tanh(10 * L1(mov, goal)), the goal on the table", (64, 64, 64)
    ),
}
"""The manipulation tasks of :mod:`cdl.envs.manipulation.tasks` (the table-top scene has the
same): reward predictors of Table 10 (Reach [128, 64] with ReLU, Tanh; Lift and Stack
[64, 64, 64] with ReLU), the true reward in torch and the scripted skill policy as
references."""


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
