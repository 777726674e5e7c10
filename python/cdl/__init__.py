"""cdl: Causal Dynamics Learning for task-independent state abstraction (Wang et al., ICML 2022).

Subpackages and modules:

* :mod:`cdl.graph` -- causal-graph analysis: partition into controllable / action-relevant /
  action-irrelevant variables, the state abstraction, multi-step influence (Rust engine).
* :mod:`cdl.spec` -- variable metadata that environments publish and models build from.
"""

from cdl import graph, spec
from cdl._core import __version__

__all__ = ["__version__", "graph", "spec"]
