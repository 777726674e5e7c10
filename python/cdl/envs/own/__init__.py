"""A user's own system, known only from its recorded transitions (``env="data"``): no simulator
and no ground truth. See ``docs/own-data.md``."""

from cdl.envs.own.family import FAMILY, OwnData

__all__ = ["FAMILY", "OwnData"]
