"""The table-top family's record in the environment registry.

The model defaults, the prediction protocol (markers perturbed for OOD states), the planner
settings and the tasks are the manipulation family's: the two scenes have the same variables and
structure.
"""

from __future__ import annotations

from typing import Any

from cdl.envs.manipulation.family import FAMILY as _MANIPULATION
from cdl.envs.registry import EnvFamily

__all__ = ["FAMILY"]


def _make(num_envs: int, seed: int, **kwargs: Any) -> Any:
    from cdl.envs.tabletop.env import TableTopEnv

    return TableTopEnv(num_envs, seed=seed, **kwargs)


def _simulator(env: Any, num_envs: int, seed: int) -> Any:
    """``num_envs`` copies of ``env``'s scene and task for the true-simulator planner (exact:
    a table-top step is a function of the state, the action and the random-walk draws)."""
    from cdl.envs.tabletop.env import TableTopEnv

    return TableTopEnv(
        num_envs,
        horizon=env.horizon,
        min_separation=env.min_separation,
        task=env.task,
        seed=seed,
        copy=False,
    )


FAMILY = EnvFamily(
    name="tabletop",
    title="Table-top (rapier)",
    make=_make,
    default_policy="skills",
    default_transitions=1_000_000,
    model_defaults=_MANIPULATION.model_defaults,
    prediction_protocol=_MANIPULATION.prediction_protocol,
    ood_note=_MANIPULATION.ood_note,
    # The paper's manipulation training (1.8M updates) is the "paper" budget of `cdl reproduce`.
    paper_steps=1_800_000,
    standard_steps=20_000,
    gym_id="cdl/TableTop-v0",
    planner=_MANIPULATION.planner,
    simulator=_simulator,
    tasks=_MANIPULATION.tasks,
)
