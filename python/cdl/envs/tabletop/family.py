"""The table-top family's record in the environment registry.

The model defaults, the prediction protocol (markers perturbed for OOD states) and the planner
settings are the manipulation family's: the two scenes have the same variables and structure.
"""

from __future__ import annotations

from typing import Any

from cdl.envs.manipulation.family import FAMILY as _MANIPULATION
from cdl.envs.registry import EnvFamily

__all__ = ["FAMILY"]


def _make(num_envs: int, seed: int, **kwargs: Any) -> Any:
    from cdl.envs.tabletop.env import TableTopEnv

    return TableTopEnv(num_envs, seed=seed, **kwargs)


FAMILY = EnvFamily(
    name="tabletop",
    title="Table-top (rapier)",
    make=_make,
    default_policy="skills",
    default_transitions=1_000_000,
    model_defaults=_MANIPULATION.model_defaults,
    prediction_protocol=_MANIPULATION.prediction_protocol,
    ood_note=_MANIPULATION.ood_note,
    standard_steps=20_000,
    gym_id="cdl/TableTop-v0",
    planner=_MANIPULATION.planner,
)
