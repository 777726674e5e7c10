"""The manipulation scene's layout without robosuite: ranges, sizes and the 23 variables.

Shared by the robosuite scene (:mod:`cdl.envs.manipulation.scene`), its skills and tasks, and
the rapier table-top env (:mod:`cdl.envs.tabletop`), which has the same variables, so that
models, skills and tasks carry over. Coordinates are in the table frame (metres; see
:mod:`cdl.envs.manipulation.scene`).
"""

from __future__ import annotations

import numpy as np

from cdl.spec import ActionSpec, Variable, VariableSpec

__all__ = [
    "ACTION_IRRELEVANT_OBJECTS",
    "ACTION_RELEVANT_OBJECTS",
    "CONTROLLABLE_OBJECTS",
    "CUBE_HALF_SIZE",
    "EEF_HIGH",
    "EEF_LOW",
    "MARKER_HIGH",
    "MARKER_LOW",
    "MAX_DISPLACEMENT",
    "OBJECT_HIGH",
    "OBJECT_LOW",
    "OBJECT_NAMES",
    "object_slices",
    "variables",
]

OBJECT_LOW = np.array([-0.3, -0.4])
OBJECT_HIGH = np.array([0.3, 0.4])
MARKER_LOW = np.array([-0.35, -0.5])
MARKER_HIGH = np.array([0.35, 0.5])
EEF_LOW = np.array([-0.3, -0.4, 0.0])
EEF_HIGH = np.array([0.3, 0.4, 0.2])
RAND_STEP_VARIANCE = 4e-6
MARKER_STEP_VARIANCE = 1e-4
CUBE_HALF_SIZE = 0.02
MARKER_RADIUS = 0.025
MARKER_HALF_HEIGHT = 0.001
MAX_DISPLACEMENT = 0.05
"""Metres of end-effector displacement per unit of action (OSC_POSITION ``output_max``)."""

OBJECT_NAMES = ("eef", "gripper", "mov", "unm", "rand", "mkr1", "mkr2", "mkr3")
_OBJECT_FIELDS = {"eef": ("x", "y", "z"), "gripper": ("l", "r")}
CONTROLLABLE_OBJECTS = ("eef", "gripper", "mov")
ACTION_RELEVANT_OBJECTS = ("unm", "rand")
ACTION_IRRELEVANT_OBJECTS = ("mkr1", "mkr2", "mkr3")


def object_slices() -> dict[str, slice]:
    """Where each object's variables sit in the 23-variable state."""
    out, start = {}, 0
    for name in OBJECT_NAMES:
        width = len(_OBJECT_FIELDS.get(name, ("x", "y", "z")))
        out[name] = slice(start, start + width)
        start += width
    return out


def variables() -> VariableSpec:
    """The ``VariableSpec`` of the scene (23 continuous variables, 4-D action in ``[-1, 1]``)."""
    state = [
        Variable(f"{name}_{field}", "continuous")
        for name in OBJECT_NAMES
        for field in _OBJECT_FIELDS.get(name, ("x", "y", "z"))
    ]
    return VariableSpec(state, ActionSpec("continuous", 4, -1.0, 1.0))
