"""The physical family's record in the environment registry: the paper's settings for it."""

from __future__ import annotations

from typing import Any

from cdl.envs.physical.env import PhysicalEnv
from cdl.envs.registry import EnvFamily, PredictionProtocol, TaskSpec
from cdl.spec import VariableSpec

__all__ = ["FAMILY"]

_ARCHITECTURE = {"feature_dim": 128, "predictor_hidden": (128, 128)}
"""CDL's (and so Reg's and Modular's) network sizes on the physical env (App. C.2, Table 4)."""


def _make(num_envs: int, seed: int, **kwargs: Any) -> PhysicalEnv:
    return PhysicalEnv(num_envs=num_envs, seed=seed, **kwargs)


def _simulator(env: PhysicalEnv, num_envs: int, seed: int) -> PhysicalEnv:
    """``num_envs`` copies of ``env``'s board (size, objects, weight order)."""
    return PhysicalEnv(
        num_envs=num_envs,
        width=env.width,
        height=env.height,
        num_objects=env.num_objects,
        num_random_objects=env.num_random_objects,
        weights=env.weights[: env.num_objects],
        seed=seed,
        episode_length=env.episode_length,
        copy=False,
    )


def _model_defaults(method: str, variant: str | None) -> dict[str, Any]:
    if method == "cdl":
        return {**_ARCHITECTURE, "threshold": 0.01}
    if method == "modular":
        return dict(_ARCHITECTURE)
    if method == "reg":
        return {**_ARCHITECTURE, "penalty": 0.0, "penalty_start": 0}
    return {}


def _protocol(spec: VariableSpec) -> PredictionProtocol:
    """In distribution only (as in the paper), every variable scored by accuracy."""
    return PredictionProtocol(tuple(range(len(spec))), "accuracy")


def _goal_reward(env: Any) -> tuple[tuple[int, ...], Any]:
    """Goal reaching in torch from the controllable objects' cells (variables ``0 .. 2N``)."""
    n, top = env.num_objects, float(env.width + env.height - 2)

    def reward(cells: Any, goal: Any) -> Any:
        return top - (cells.float() - goal.float()).abs().sum(dim=1) / n

    return tuple(range(2 * n)), reward


GOAL = TaskSpec(
    name="goal",
    description="Goal reaching (the release's physical task): the env's dense reward, width + "
    "height - 2 minus the mean L1 distance of the controllable objects to their goal cells",
    reward_scale=lambda env: 1.0,
    goal_classes=lambda env: (env.width, env.height) * env.num_objects,
    reward_hidden=(64, 64, 64),
    paper_updates={None: 2_000_000},
    true_reward=_goal_reward,
)

FAMILY = EnvFamily(
    name="physical",
    make=_make,
    default_policy="scripted",
    default_transitions=2_000_000,
    model_defaults=_model_defaults,
    prediction_protocol=_protocol,
    ood_note="in-distribution only, as in the paper",
    cmi_bound=True,
    paper_steps=2_000_000,
    standard_steps=2_500,
    paper_results={
        (None, m): {k: (1.0, 0.0) for k in ("accuracy", "recall", "precision", "f1", "roc_auc")}
        for m in ("cdl", "reg")
    },
    gym_id="cdl/Physical-v0",
    simulator=_simulator,
    # Table 10's physical column: L = 1, J = 128, K = 32, N = 10 (its exploration noise applies
    # to continuous actions; the physical actions are discrete and get none).
    planner={"horizon": 1, "candidates": 128, "elites": 32, "iterations": 10},
    tasks={"goal": GOAL},
)
