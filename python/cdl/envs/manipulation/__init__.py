"""The paper's manipulation environment on robosuite (Sec. 4.1, App. C.1.2, C.2.3, D.4).

* :mod:`~cdl.envs.manipulation.scene` -- the robosuite table-top scene (UR5e, OSC_POSITION,
  10 Hz; ``mov`` / ``unm`` / ``rand`` cubes and three visual markers; table-frame state);
* :mod:`~cdl.envs.manipulation.env` -- :class:`ManipulationEnv`, the batched gymnasium env with
  ``variables``, ``set_state`` and the documented ``ground_truth_graph()``;
* :mod:`~cdl.envs.manipulation.skills` -- reach, grasp, lift, push, open, atomic and the
  Uniform collection policy;
* :mod:`~cdl.envs.manipulation.tasks` -- Reach, Lift, Stack rewards and goal sampling;
* :mod:`~cdl.envs.manipulation.collect` -- parallel, chunked, resumable collection
  (``cdl collect manipulation``);
* :mod:`~cdl.envs.manipulation.family` -- its record in the environment registry.

Importing this package does not import robosuite: its names load on first access (robosuite
takes a few seconds to import), and the registry record :data:`FAMILY` needs none of them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# ``collect`` (robosuite-free at import) is bound here so that the submodule of the same name
# never shadows the function.
from cdl.envs.manipulation.collect import collect
from cdl.envs.manipulation.family import FAMILY

if TYPE_CHECKING:
    from cdl.envs.manipulation.env import (
        ManipulationEnv,
        ground_truth_graph,
        make_single,
        variables,
    )
    from cdl.envs.manipulation.scene import TableTopScene
    from cdl.envs.manipulation.skills import (
        SKILLS,
        Atomic,
        Grasp,
        Lift,
        Open,
        Push,
        Reach,
        Skill,
        UniformPolicy,
    )
    from cdl.envs.manipulation.tasks import TASKS, reward, sample_goal

_LAZY = {
    **dict.fromkeys(("ManipulationEnv", "ground_truth_graph", "make_single", "variables"), "env"),
    "TableTopScene": "scene",
    **dict.fromkeys(
        ("SKILLS", "Atomic", "Grasp", "Lift", "Open", "Push", "Reach", "Skill", "UniformPolicy"),
        "skills",
    ),
    **dict.fromkeys(("TASKS", "reward", "sample_goal"), "tasks"),
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'cdl.envs.manipulation' has no attribute {name!r}")
    return getattr(importlib.import_module(f"cdl.envs.manipulation.{module}"), name)


__all__ = [
    "FAMILY",
    "SKILLS",
    "TASKS",
    "Atomic",
    "Grasp",
    "Lift",
    "ManipulationEnv",
    "Open",
    "Push",
    "Reach",
    "Skill",
    "TableTopScene",
    "UniformPolicy",
    "collect",
    "ground_truth_graph",
    "make_single",
    "reward",
    "sample_goal",
    "variables",
]
