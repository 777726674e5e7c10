"""Dynamics models: CDL (:mod:`cdl.models.cdl`) and the baselines, behind one interface.

Every model subclasses :class:`~cdl.models.base.DynamicsModel` and is listed in :data:`METHODS`
under its ``--method`` name; ``METHODS[name](spec, METHODS[name].Config.for_env(env, variant))``
builds one. Shared vectorised building blocks live in :mod:`cdl.models.layers`.
"""

from __future__ import annotations

from cdl.models.base import DynamicsModel, ModelConfig

__all__ = [
    "CDL",
    "METHODS",
    "NPS",
    "CDLConfig",
    "DynamicsModel",
    "ModelConfig",
    "NPSConfig",
    "register",
]

METHODS: dict[str, type[DynamicsModel]] = {}
"""``--method`` name -> model class."""


def register(cls: type[DynamicsModel]) -> type[DynamicsModel]:
    """Class decorator: add ``cls`` to :data:`METHODS` under ``cls.name``; its ``Config`` takes
    the environments' defaults for that name (:meth:`ModelConfig.for_env`) unless the config
    class already names a method of its own."""
    if cls.name in METHODS and METHODS[cls.name] is not cls:
        raise ValueError(f"method name {cls.name!r} is already registered")
    METHODS[cls.name] = cls
    if "method" not in vars(cls.Config):
        cls.Config.method = cls.name
    return cls


# Built-in methods register themselves on import (baselines: add their module here).
from cdl.models import cdl as _cdl  # noqa: E402
from cdl.models import gnn as _gnn  # noqa: E402, F401
from cdl.models import mlp as _mlp  # noqa: E402, F401
from cdl.models import modular as _modular  # noqa: E402, F401
from cdl.models import nps as _nps  # noqa: E402
from cdl.models import reg as _reg  # noqa: E402, F401

CDL = _cdl.CDL
CDLConfig = _cdl.CDLConfig
NPS = _nps.NPS
NPSConfig = _nps.NPSConfig
