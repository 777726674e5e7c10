"""Benchmark environments of the paper, batched in Rust, with a gymnasium API.

* :class:`~cdl.envs._vector.RustVectorEnv` -- the generic gymnasium ``VectorEnv`` over a Rust
  core (observation/action spaces from :class:`cdl.spec.VariableSpec`, NEXT_STEP autoreset,
  ``set_state``, ``ground_truth_graph``); :class:`~cdl.envs._vector.SingleEnv` is its
  single-env adapter for ``gymnasium.make``.
"""

from cdl.envs._vector import RustVectorEnv, SingleEnv

__all__ = ["RustVectorEnv", "SingleEnv"]
