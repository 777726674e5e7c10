"""The chemical environment (paper Sec. 4.1, App. C.1.1): :class:`ChemicalEnv`, batched in Rust
(:mod:`cdl.envs.chemical.env`), and its registry record (:mod:`cdl.envs.chemical.family`)."""

from cdl.envs.chemical.env import GRAPH_NAMES, ChemicalEnv, chemical_variables, make_single
from cdl.envs.chemical.family import FAMILY, PAPER_THRESHOLDS

__all__ = [
    "FAMILY",
    "GRAPH_NAMES",
    "PAPER_THRESHOLDS",
    "ChemicalEnv",
    "chemical_variables",
    "make_single",
]
