"""Transition-collection policies learned online with CDL (paper Sec. 3.4, App. C.3).

* :mod:`cdl.policies.rewards`: the intrinsic rewards, PredDiff (Eq. 5) and Curiosity, from the
  live CDL model;
* :mod:`cdl.policies.ppo`: a small PPO with GAE (App. C.3, Table 7) and the chemical agent, a
  factorised categorical over (object, colour);
* :mod:`cdl.policies.hippo`: the manipulation agent over the scripted skills (skill, object and
  skill-parameter nets; the HiPPO rule);
* :mod:`cdl.policies.joint`: the joint loop (collect with the policy, update CDL, reward with
  the current model, update the policy) with checkpoints and exact resume.
"""

from __future__ import annotations

from cdl.policies.rewards import REWARDS, IntrinsicReward

__all__ = ["REWARDS", "IntrinsicReward"]
