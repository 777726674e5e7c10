"""Downstream tasks (paper Sec. 3.5, 4.4, App. D.4): learn a reward predictor in the abstract
space of a frozen causal dynamics model and plan with the CEM over both.

* :class:`TaskConfig`, :func:`learn_task` -> :class:`TaskResult` with the :class:`TaskAgent`
  (``act``, ``save``) and its summary: the learning curve, ID and OOD episode rewards beside
  the true-simulator planner's (the ceiling) and random actions'.
* :class:`RewardPredictor` -- ``R(phi(s), a, g)``, the L1-trained MLP of Eq. 7 (Table 10).

The tasks of each environment family are its registry record's ``tasks``
(:class:`cdl.envs.TaskSpec`): chemical ``match``, physical ``goal``.
"""

from cdl.tasks.agent import TaskAgent, TaskConfig, TaskResult, learn_task
from cdl.tasks.reward import RewardPredictor

__all__ = ["RewardPredictor", "TaskAgent", "TaskConfig", "TaskResult", "learn_task"]
