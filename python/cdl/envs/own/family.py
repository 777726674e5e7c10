"""The registry record of ``env="data"``: training on a user's own transitions.

There is no environment to step: :class:`OwnData` stands in for one in a training run and
carries only the variables (from ``variables=SPEC.json``, or from the dataset directory's
``spec.json``). With no ground truth a run reports the learned graph, its partition, the CMI
scores, held-out log-likelihoods and the edges' bootstrap confidence instead of accuracy
(``cdl stability`` compares runs of several seeds)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from cdl.envs.registry import EnvFamily
from cdl.spec import VariableSpec, load_variables

__all__ = [
    "FACTORED_ARCHITECTURE",
    "FAMILY",
    "NORMAL_HEAD_METHODS",
    "OWN_DATA_MODEL_DEFAULTS",
    "OwnData",
]

OWN_DATA_MODEL_DEFAULTS: dict[str, Any] = {
    "std_relative": True,
    "std_range": (0.001, 1.0),
    "residual": True,
}
"""Model settings on a user's data, for every method with Normal heads: the standard deviation
of a continuous variable's prediction lies between 0.001 and 1 times the spread of its change
in the training data (``std_relative``), whatever the data's units, and the networks predict
the change (``residual``). The paper's ``std_range = (0.001, 0.01)`` is in the units of its own
environments and gives unit-scale data a loss in the tens of thousands."""


class OwnData:
    """The stand-in env of a run on a user's own data: :attr:`variables` and nothing to step."""

    num_envs = 0

    def __init__(self, variables: VariableSpec, source: str) -> None:
        self.variables = variables
        self.source = source

    def __repr__(self) -> str:
        return f"OwnData({self.source!r}, {len(self.variables)} variables)"


def _make(num_envs: int, seed: int, data: str | None = None, variables: str | None = None) -> Any:
    if not data:
        raise ValueError(
            "env='data' trains on your own transitions: pass data=PATH (--data PATH) and, for "
            "an array or table file, variables=SPEC.json (--variables SPEC.json)"
        )
    if variables is not None:
        return OwnData(load_variables(variables), data)
    spec_path = Path(data) / "spec.json"
    if not spec_path.is_file():
        raise ValueError(
            f"data={data!r} is not a dataset directory: describe its variables with "
            "variables=SPEC.json (`cdl data inspect PATH --write-variables SPEC.json` drafts one)"
        )
    try:
        stored = json.loads(spec_path.read_text())["variables"]
        return OwnData(VariableSpec.from_dict(stored), data)
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{spec_path}: no readable variables ({exc})") from exc


def _label(kwargs: Mapping[str, Any]) -> str:
    data = kwargs.get("data")
    return f"data {Path(str(data)).name}" if data else "data"


NORMAL_HEAD_METHODS = ("cdl", "reg", "modular", "mlp", "gnn")
"""The built-in methods whose ``Config`` has the fields of :data:`OWN_DATA_MODEL_DEFAULTS`."""

FACTORED_ARCHITECTURE: dict[str, Any] = {"feature_dim": 128, "predictor_hidden": (128, 64)}
"""CDL's (and Reg's and Modular's) network on own data: the paper's manipulation network
(App. C.2). The chemical network (``feature_dim`` 64, ``(64, 32)``) underfits sums of continuous
inputs through CDL's max-pooled features (on the linear system of ``tests/test_own_data.py``
it reported a spurious edge that the wider network does not)."""


def _model_defaults(method: str, variant: str | None) -> dict[str, Any]:
    if method not in NORMAL_HEAD_METHODS:
        return {}
    if method in ("cdl", "reg", "modular"):
        return {**OWN_DATA_MODEL_DEFAULTS, **FACTORED_ARCHITECTURE}
    return dict(OWN_DATA_MODEL_DEFAULTS)


FAMILY = EnvFamily(
    name="data",
    make=_make,
    title="Own data",
    config_fields=("data", "variables"),
    label=_label,
    requires_data="env='data' trains on your own transitions: pass data=PATH (--data PATH)",
    model_defaults=_model_defaults,
    ood_note="no environment: held-out transitions only",
)
