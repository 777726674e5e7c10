"""The table-top scene on rapier3d: the manipulation scene's causal structure, fast.

* :mod:`~cdl.envs.tabletop.env` -- :class:`TableTopEnv` (batched in Rust, crate
  ``cdl-tabletop``), its structural ``ground_truth_graph()`` and the interventional
  :func:`check_ground_truth`;
* :mod:`~cdl.envs.tabletop.draw` -- top and side views of a state (matplotlib);
* :mod:`~cdl.envs.tabletop.family` -- its record in the environment registry.

Variables, skills and tasks are shared with :mod:`cdl.envs.manipulation` (robosuite is not
needed). See ``docs/tabletop.md``.
"""

from __future__ import annotations

from cdl.envs.tabletop.env import (
    GraphCheck,
    TableTopEnv,
    check_ground_truth,
    ground_truth_graph,
    make_single,
    variables,
)
from cdl.envs.tabletop.family import FAMILY

__all__ = [
    "FAMILY",
    "GraphCheck",
    "TableTopEnv",
    "check_ground_truth",
    "ground_truth_graph",
    "make_single",
    "variables",
]
