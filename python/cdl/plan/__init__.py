"""Planning with causal dynamics models (paper Sec. 3.5, App. D.4).

* :class:`CEM` -- the batched cross-entropy method in Rust (``cdl-plan``): ``B`` problems at
  once, Gaussian or categorical beliefs, ask / tell, the paper's exploration rules;
  :class:`CEMConfig` its settings (defaults: Table 10's chemical column; each environment
  family's are ``cdl.envs.get_family(name).planner``); :class:`TorchCEM` the same algorithm
  in torch, a reference.
* :func:`plan` -- one planning step over a learned (abstract) dynamics model and a reward.
* :class:`SimulatorPlanner` -- CEM over ``B x J`` copies of the true simulator: the ceiling a
  learned agent is measured against, and a fast model-predictive controller of its own.
"""

from cdl.plan.cem import CEM, CEMConfig, TorchCEM
from cdl.plan.planners import Reward, SimulatorPlanner, plan, score_with_model

__all__ = ["CEM", "CEMConfig", "Reward", "SimulatorPlanner", "TorchCEM", "plan", "score_with_model"]
