"""Transition-collection policies learned online with CDL (paper Sec. 3.4, App. C.3).

* :mod:`cdl.policies.rewards`: the intrinsic rewards, PredDiff (Eq. 5) and Curiosity, from the
  live CDL model;
* :mod:`cdl.policies.ppo`: a small PPO with GAE (App. C.3, Table 7) and the chemical agent, a
  factorised categorical over (object, colour);
* :mod:`cdl.policies.joint`: the joint loop (collect with the policy, update CDL, reward with
  the current model, update the policy) with checkpoints and exact resume;
* :mod:`cdl.policies.procrastination`: what a policy spends its steps on (Sec. 5.2.3);
* :mod:`cdl.policies.compare`: ``cdl reproduce policies``, the comparison of the three;
* :mod:`cdl.policies.cli`: ``cdl collect --policy``.

``import cdl.policies`` is light (``cdl --help`` reads :data:`POLICIES`); the modules load on
first use of their names.
"""

from __future__ import annotations

import importlib
from typing import Any

POLICIES = ("preddiff", "curiosity", "uniform")
"""The collection policies of ``cdl collect --policy``."""

_LAZY = {
    "IntrinsicReward": "rewards",
    "CollectConfig": "joint",
    "collect_jointly": "joint",
    "PPOConfig": "ppo",
}

__all__ = ["POLICIES", "CollectConfig", "IntrinsicReward", "PPOConfig", "collect_jointly"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"cdl.policies.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'cdl.policies' has no attribute {name!r}")
