"""The table-top family's record in the environment registry.

The model defaults, the prediction protocol (markers perturbed for OOD states) and the planner
settings are the manipulation family's: the two scenes have the same variables and structure.
"""

from __future__ import annotations

from typing import Any

from cdl.envs.manipulation.family import FAMILY as _MANIPULATION
from cdl.envs.registry import EnvFamily, TaskSpec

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
    )


TASKS = {
    "reach": _task("reach", "Reach (App. D.4): 1 - tanh(10 * L1(eef, goal))", (128, 64)),
    "lift": _task("lift", "Lift (App. D.4): grasp mov and carry it to the goal", (64, 64, 64)),
    "stack": _task("stack", "Stack (App. D.4): put mov on top of unm", (64, 64, 64)),
    "push": _task(
        "push", "Push: 1 - tanh(10 * L1(mov, goal)), the goal on the table", (64, 64, 64)
    ),
}
"""The manipulation tasks of :mod:`cdl.envs.manipulation.tasks`; reward predictors of Table 10
(Reach [128, 64], Lift and Stack [64, 64, 64])."""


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
    tasks=TASKS,
)
