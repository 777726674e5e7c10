"""Training a dynamics model on transitions of an environment (``cdl train``).

* :mod:`cdl.train.config` -- :class:`TrainConfig`, every setting of a run (the CLI's flags are
  generated from its fields), and :data:`FAST_SETTINGS` (``--fast``);
* :mod:`cdl.train.loop` -- :func:`train`, the loop, which reads top to bottom;
* :mod:`cdl.train.checkpoint` -- atomic checkpoints, exact resume, :func:`load_run`;
* :mod:`cdl.train.run_dir` -- the run directory's env (rebuilt exactly) and data;
* :mod:`cdl.train.cli` -- ``cdl train``'s flags and printed report.

``import cdl.train`` is light: the loop (which needs torch) loads on first use of its names.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from cdl.train.config import FAST_SETTINGS, TrainConfig

if TYPE_CHECKING:
    from cdl.train.checkpoint import load_run
    from cdl.train.loop import TrainResult, train, train_dynamics

_LAZY = {
    "TrainResult": "loop",
    "train": "loop",
    "train_dynamics": "loop",
    "load_run": "checkpoint",
}

__all__ = ["FAST_SETTINGS", "TrainConfig", "TrainResult", "load_run", "train", "train_dynamics"]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'cdl.train' has no attribute {name!r}")
    return getattr(importlib.import_module(f"cdl.train.{module}"), name)
