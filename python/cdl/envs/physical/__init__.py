"""The physical (weighted block-pushing) environment (paper App. C.1.3): :class:`PhysicalEnv`,
batched in Rust with its exhaustively enumerated ground truth (:mod:`cdl.envs.physical.env`),
and its registry record (:mod:`cdl.envs.physical.family`)."""

from cdl.envs.physical.env import (
    BLOCKED,
    OUTCOMES,
    GroundTruth,
    MoveCounts,
    PhysicalEnv,
    cache_dir,
    ground_truth,
    make_single,
    physical_variables,
)
from cdl.envs.physical.family import FAMILY

__all__ = [
    "BLOCKED",
    "FAMILY",
    "OUTCOMES",
    "GroundTruth",
    "MoveCounts",
    "PhysicalEnv",
    "cache_dir",
    "ground_truth",
    "make_single",
    "physical_variables",
]
