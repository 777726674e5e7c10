"""The settings of a task-learning run: :class:`TaskConfig` (``cdl task``'s flags are generated
from its fields and their docs)."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np

from cdl._config_fields import check_fields

__all__ = ["TaskConfig"]


@dataclasses.dataclass
class TaskConfig:
    """Every setting of a task-learning run (defaults: Table 10's, but for the step budgets)."""

    model: str = ""
    """The finished ``cdl train`` run directory whose model is used (frozen)."""
    task: str | None = None
    """A task of the run's environment family (chemical: match; physical: goal; table-top:
    reach, lift, stack, push); ``None``: the family's first, the one its task grid runs. The
    run directory stores the name."""
    abstraction: Literal["learned", "full", "true"] = "learned"
    """The state the agent plans and learns in: the model's causal abstraction, every
    variable, or the ground truth's abstraction."""
    reward_input: Literal["next", "current"] = "next"
    """The state the reward predictor reads: ``next``, the state a step leads to (observed in
    learning, the model's prediction in planning; the release's default), or ``current``, the
    state the step starts from (then the predictor itself must learn what the action does)."""
    num_envs: int = 16
    """Environments stepped (and planned for) together."""
    env_steps: int = 200
    """Batched environment steps of learning (each steps every env once)."""
    random_steps: int = 0
    """The first of the ``env_steps`` act uniformly at random instead of planning, so that the
    reward predictor first learns from transitions that do not depend on it (the release's
    ``init_steps``: 10,000 single-env steps for every task)."""
    reward_updates: int = 1
    """Reward-predictor updates per batched environment step."""
    batch_size: int = 32
    """Stored transitions per reward-predictor update (Table 10)."""
    lr: float = 3e-4
    """Adam learning rate of the reward predictor (Table 10)."""
    eval_episodes: int = 100
    """Episodes of each evaluation (ID and OOD)."""
    curve_every: int = 20
    """Batched environment steps between learning-curve points."""
    seed: int = 0
    """Seeds the environments, the planner and the reward predictor."""
    out: str | None = None
    """The run directory: result.json, the figures, the agent, TensorBoard logs (``tb/``) and
    checkpoints (:mod:`cdl.tasks.run_dir`); None keeps everything in memory."""
    progress: bool = True
    """Show a progress bar."""
    checkpoint_minutes: float = 5.0
    """Checkpoint at the first end of an episode round after this many minutes."""
    checkpoint_every: int = 0
    """Also checkpoint after every this many episode rounds (0: by time only)."""

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field."""
        if not self.model:
            raise ValueError("model must name a finished `cdl train` run directory")
        for name in (
            "num_envs",
            "env_steps",
            "reward_updates",
            "batch_size",
            "eval_episodes",
            "curve_every",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        r = self.random_steps
        if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r <= self.env_steps:
            raise ValueError(
                f"random_steps must be an integer in [0, env_steps = {self.env_steps}], got {r!r}"
            )
        if self.abstraction not in ("learned", "full", "true"):
            raise ValueError(
                f"abstraction must be 'learned', 'full' or 'true', got {self.abstraction!r}"
            )
        if self.reward_input not in ("next", "current"):
            raise ValueError(f"reward_input must be 'next' or 'current', got {self.reward_input!r}")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr}")
        if not (np.isfinite(self.checkpoint_minutes) and self.checkpoint_minutes > 0):
            raise ValueError(
                f"checkpoint_minutes must be a finite number > 0, got {self.checkpoint_minutes}"
            )
        every = self.checkpoint_every
        if isinstance(every, bool) or not isinstance(every, int) or every < 0:
            raise ValueError(f"checkpoint_every must be an integer >= 0, got {every!r}")

    def with_task_of(self, family: Any) -> TaskConfig:
        """This config with ``task`` named: ``family``'s first task where it is ``None``
        (``ValueError`` naming the model when the family has none)."""
        if self.task is not None:
            return self
        if not family.tasks:
            raise ValueError(f"model: env {family.name!r} of {self.model} has no tasks")
        return dataclasses.replace(self, task=next(iter(family.tasks)))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TaskConfig:
        check_fields(cls, data)
        return cls(**data)
