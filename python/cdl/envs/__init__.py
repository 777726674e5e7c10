"""Benchmark environments of the paper, batched in Rust, with a gymnasium API, and the registry
that tells the rest of the package about each environment family.

* :class:`ChemicalEnv` -- the chemical environment (Sec. 4.1, App. C.1.1); registered as
  ``cdl/Chemical-v0`` (``gymnasium.make`` gives one env, ``gymnasium.make_vec(...,
  vectorization_mode="vector_entry_point")`` the Rust-batched ``VectorEnv``).
* :class:`PhysicalEnv` -- the physical (weighted block-pushing) environment (App. C.1.3) with
  exhaustively enumerated ground truth; registered as ``cdl/Physical-v0`` (same entry points).
* :class:`~cdl.envs._vector.RustVectorEnv` -- the generic gymnasium ``VectorEnv`` over a Rust
  core (observation/action spaces from :class:`cdl.spec.VariableSpec`, NEXT_STEP autoreset,
  ``set_state``, ``ground_truth_graph``); :class:`~cdl.envs._vector.SingleEnv` is its
  single-env adapter for ``gymnasium.make``.
* ``ManipulationEnv`` -- the robosuite manipulation environment (:mod:`cdl.envs.manipulation`;
  Sec. 4.1, App. C.1.2); registered as ``cdl/Manipulation-v0`` when robosuite is installed and
  imported on first access (robosuite takes seconds to import).
* :class:`TableTopEnv` -- the manipulation scene's causal structure on rapier3d, batched in
  Rust with continuous actions, a structural ground truth checked by interventions, the same
  variables, skills and tasks (:mod:`cdl.envs.tabletop`); registered as ``cdl/TableTop-v0``.
* :mod:`cdl.envs.registry` -- :class:`EnvFamily`, one record per family, and
  :func:`get_family`, which every other module uses instead of comparing names.

* ``env="data"`` -- a user's own system known only from its transitions (:mod:`cdl.envs.own`):
  no simulator, no ground truth.

Each family is one folder (``chemical/``, ``physical/``, ``manipulation/``, ``tabletop/``,
``own/``) whose ``FAMILY`` record is registered by one line below.
"""

import importlib.util
from typing import TYPE_CHECKING, Any

import gymnasium

from cdl.envs import chemical, manipulation, own, physical, tabletop
from cdl.envs._vector import RustVectorEnv, SingleEnv
from cdl.envs.chemical import ChemicalEnv
from cdl.envs.physical import PhysicalEnv
from cdl.envs.registry import (
    EnvFamily,
    OODSetting,
    PredictionProtocol,
    TaskSpec,
    families,
    get_family,
    register_family,
    unregister_family,
)
from cdl.envs.tabletop import TableTopEnv

if TYPE_CHECKING:
    from cdl.envs.manipulation import ManipulationEnv

register_family(chemical.FAMILY)
register_family(physical.FAMILY)
register_family(manipulation.FAMILY)
register_family(tabletop.FAMILY)
register_family(own.FAMILY)


def _register_gym(env_id: str, entry_point: str, vector_entry_point: str) -> None:
    if env_id not in gymnasium.registry:
        gymnasium.register(
            id=env_id, entry_point=entry_point, vector_entry_point=vector_entry_point
        )


_register_gym("cdl/Chemical-v0", "cdl.envs.chemical:make_single", "cdl.envs.chemical:ChemicalEnv")
_register_gym("cdl/Physical-v0", "cdl.envs.physical:make_single", "cdl.envs.physical:PhysicalEnv")
_register_gym("cdl/TableTop-v0", "cdl.envs.tabletop:make_single", "cdl.envs.tabletop:TableTopEnv")
if importlib.util.find_spec("robosuite") is not None:
    _register_gym(
        "cdl/Manipulation-v0",
        "cdl.envs.manipulation:make_single",
        "cdl.envs.manipulation:ManipulationEnv",
    )


def __getattr__(name: str) -> Any:
    if name == "ManipulationEnv":
        return manipulation.ManipulationEnv
    raise AttributeError(f"module 'cdl.envs' has no attribute {name!r}")


__all__ = [
    "ChemicalEnv",
    "EnvFamily",
    "ManipulationEnv",
    "OODSetting",
    "PhysicalEnv",
    "PredictionProtocol",
    "RustVectorEnv",
    "SingleEnv",
    "TableTopEnv",
    "TaskSpec",
    "families",
    "get_family",
    "register_family",
    "unregister_family",
]
