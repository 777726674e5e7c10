"""cdl: Causal Dynamics Learning for task-independent state abstraction (Wang et al., ICML 2022).

Subpackages and modules:

* :mod:`cdl.graph` -- causal-graph analysis: partition into controllable / action-relevant /
  action-irrelevant variables, the state abstraction, multi-step influence (Rust engine).
* :mod:`cdl.spec` -- variable metadata that environments publish and models build from.
* :mod:`cdl.models`, :mod:`cdl.data`, :mod:`cdl.train` -- CDL and the baselines, transition
  datasets, the training loop; :func:`train_dynamics` (imported lazily, it needs torch).
"""

from typing import Any

from cdl import graph, spec
from cdl._core import __version__

__all__ = ["TrainConfig", "__version__", "graph", "spec", "train_dynamics"]


def __getattr__(name: str) -> Any:
    if name in ("train_dynamics", "TrainConfig"):
        from cdl import train

        return getattr(train, name)
    if name in ("data", "envs", "eval", "models", "plan", "tasks", "train"):
        import importlib

        return importlib.import_module(f"cdl.{name}")
    raise AttributeError(f"module 'cdl' has no attribute {name!r}")
