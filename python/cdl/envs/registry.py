"""The environment registry: one :class:`EnvFamily` record per environment family.

Everything the rest of the package needs to know about an environment lives in its record,
which the environment's own folder defines and :mod:`cdl.envs` registers (one line each):

* how to build the batched env from a training config (:attr:`EnvFamily.make`,
  :attr:`EnvFamily.config_fields`) and how to rebuild its exact mechanism from the parameters a
  run directory stores (:attr:`EnvFamily.rebuild`);
* its default collection policy and dataset size (the paper's);
* the paper's per-method model defaults (CMI threshold, network sizes, Reg's penalty);
* its prediction / OOD protocol (:class:`PredictionProtocol`), whether
  :func:`cdl.eval.oracle.cmi_upper_bound` supports it, and its labels;
* the reproduction grid's variants (chemical: the graphs), budgets and the paper's results;
* the planner's settings (Table 10) and how to copy the env for the true-simulator planner.

``train``, ``collect``, the models' defaults, ``eval``, ``reproduce``, the CLI and the benchmarks
look the family up by name with :func:`get_family`; no module outside :mod:`cdl.envs` compares
an environment name. A user's own environment family is one :func:`register_family` call (see
``docs/envs.md``, "Adding an environment").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from cdl.spec import VariableSpec

__all__ = [
    "EnvFamily",
    "OODSetting",
    "PredictionProtocol",
    "TaskSpec",
    "families",
    "get_family",
    "register_family",
    "unregister_family",
]

Metric = Literal["accuracy", "log_likelihood"]
PaperMetrics = Mapping[str, tuple[float, float | None]]
"""``{metric: (mean, std)}`` of one method on one variant, as the paper reports them."""


@dataclasses.dataclass(frozen=True)
class OODSetting:
    """A further out-of-distribution condition of a :class:`PredictionProtocol`: the start
    states ``select`` keeps, with the ``perturbed`` columns replaced by ``draw``'s values,
    scored on the ``scored`` columns against the recorded successors.

    ``select`` must keep only start states whose recorded successors of the scored variables
    do not depend on the perturbed ones, whatever ``draw`` puts there (manipulation: ``rand``
    out of reach of the end-effector and ``mov`` for the whole horizon, so that no contact
    with it happens in the recorded episode nor in the perturbed one)."""

    name: str
    description: str
    perturbed: tuple[int, ...]
    scored: tuple[int, ...]
    select: Callable[[Any, int], Any]
    """``select(obs [N, d], horizon) -> bool [N]``: the start states the setting uses."""
    draw: Callable[[Any, int, Any], Any]
    """``draw(obs [n, d], horizon, rng) -> [n, len(perturbed)]``: the perturbed values."""

    def to_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "description": self.description,
            "perturbed": list(self.perturbed),
            "scored": list(self.scored),
        }


@dataclasses.dataclass(frozen=True)
class PredictionProtocol:
    """Which variables an OOD state perturbs, which ones are scored, and how (paper Sec. 4.3,
    App. D.2.2; used by :func:`cdl.eval.prediction.evaluate_prediction`)."""

    scored: tuple[int, ...]
    """Indices of the variables the metric is computed on."""
    metric: Metric
    """The headline metric: ``accuracy`` (categorical scored variables) or ``log_likelihood``."""
    perturbed: tuple[int, ...] = ()
    """Indices replaced by ``N(0, sigma^2)`` draws in OOD start states."""
    sigmas: tuple[float, ...] = ()
    """OOD noise scales; empty for an in-distribution-only protocol."""
    figure_sigma: float | None = None
    """The sigma of the paper's 1-step ID vs OOD figure."""
    settings: tuple[OODSetting, ...] = ()
    """Further OOD conditions, each on its own start states and scored variables."""

    def to_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "scored": list(self.scored),
            "metric": self.metric,
            "perturbed": list(self.perturbed),
            "sigmas": list(self.sigmas),
            "figure_sigma": self.figure_sigma,
        }
        if self.settings:
            out["settings"] = [setting.to_dict() for setting in self.settings]
        return out


TrueReward = tuple[tuple[int, ...], Callable[[Any, Any], Any]]
"""``(reads, reward)`` of :attr:`TaskSpec.true_reward`."""


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A downstream task of an environment family (paper Sec. 4.4, App. D.4): its reward is the
    env's own reward times :attr:`reward_scale`, its goal the env's ``goal``."""

    name: str
    description: str
    reward_scale: Callable[[Any], float]
    """``reward_scale(env)``: the factor from the env's reward to the task's (chemical Match:
    the number of objects, so the task reward counts the objects on their goal colors)."""
    goal_classes: Callable[[Any], tuple[int, ...]]
    """``goal_classes(env)``: the number of classes of each goal entry (one-hot encoded for the
    reward predictor; 0 for a continuous entry, given as its value)."""
    reward_hidden: tuple[int, ...] = (64, 64)
    """The reward predictor's hidden widths (Table 10)."""
    reward_activations: tuple[str, ...] | None = None
    """The activation after each hidden layer (``"relu"`` or ``"tanh"``; Table 10: ReLU each,
    Reach ReLU then Tanh); ``None``: ReLU each."""
    ood_reset: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """``reset(options=...)`` of out-of-distribution episodes (chemical: positions from the far
    distribution of the prediction evaluation)."""
    env_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Keyword arguments the task adds to the env's (table-top: ``task="lift"``, which selects
    the env's reward)."""
    paper_updates: Mapping[str | None, int] = dataclasses.field(default_factory=dict)
    """The reward predictor's training steps in the paper by variant (Table 10: chemical
    collider 300K, chain and full 1M; physical 2M), the ``paper`` budget of
    ``cdl reproduce tasks``; empty where the paper gives none."""
    true_reward: Callable[[Any], TrueReward] | None = None
    """``true_reward(env) -> (reads, reward)``: the task's reward in torch from the state a
    step leads to, ``reward(x, goal) -> [N]`` with ``x [N, len(reads)]`` the state variables
    ``reads`` and ``goal [N, g]``, on the task's scale. The evaluation plans with the learned
    model and this reward beside the agent (what a perfect reward predictor would reach with
    the model); ``None`` where the family gives none."""
    scripted: Callable[[Any], Callable[[Any, Any], Any]] | None = None
    """``scripted(env) -> act(obs, goal)``: a scripted reference policy for one batch of
    ``env``'s episodes (a fresh one per batch), evaluated beside the agent where no
    true-simulator planner can be afforded (manipulation:
    :class:`cdl.envs.manipulation.tasks.ScriptedTaskPolicy`); ``None`` where the family gives
    none."""


def in_distribution_protocol(spec: VariableSpec) -> PredictionProtocol:
    """Every variable scored in distribution: by accuracy when all are categorical, else by
    log-likelihood (the default of a family that defines no protocol of its own)."""
    categorical = all(v.is_categorical for v in spec.state)
    return PredictionProtocol(
        tuple(range(len(spec))), "accuracy" if categorical else "log_likelihood"
    )


def _no_model_defaults(method: str, variant: str | None) -> dict[str, Any]:
    return {}


def _plain_label(name: str) -> Callable[[Mapping[str, Any]], str]:
    return lambda kwargs: name


@dataclasses.dataclass(frozen=True)
class EnvFamily:
    """What the package knows about one environment family (see the module docstring).

    Only :attr:`name` and :attr:`make` are required; the rest defaults to a plain family
    without a reproduction grid, paper results or CMI bound.
    """

    name: str
    """The ``env`` name of configs, datasets and the CLI (``"chemical"``)."""
    make: Callable[..., Any]
    """``make(num_envs, seed, **kwargs)``: the batched env (a ``VectorEnv`` with ``variables``,
    ``num_envs``, ``reset`` and ``step``; ``ground_truth_graph()`` where the truth is known)."""
    title: str = ""
    """Report heading (``"Chemical"``); default: the name capitalised."""
    config_fields: tuple[str, ...] = ()
    """:class:`cdl.train.TrainConfig` fields passed to :attr:`make` as keyword arguments
    (chemical: ``num_objects``, ``num_colors``, ``graph``); ``env_kwargs`` add to them."""
    variant_argument: str | None = None
    """The keyword argument that names the variant (chemical: ``"graph"``), which selects the
    model defaults and the paper's results."""
    variants: tuple[str | None, ...] = (None,)
    """The variants of the reproduction grid (chemical: collider, chain, full)."""
    label: Callable[[Mapping[str, Any]], str] | None = None
    """``label(kwargs)``: a short name of one configuration (``"chemical collider10"``);
    default: the family name."""
    rebuild: Callable[[Mapping[str, npt.NDArray[Any]], int, int, dict[str, Any]], Any] | None = None
    """``rebuild(params, num_envs, seed, kwargs)``: the env with the mechanism of ``params`` (what
    the env's ``export_params()`` returned, stored as ``env_params.npz`` in a run directory)."""
    default_policy: str = "random"
    """The collection policy of :func:`cdl.data.collect` (the paper's)."""
    default_transitions: int = 100_000
    """Transitions a run collects by default (the paper's dataset size)."""
    requires_data: str | None = None
    """Set for families that cannot collect inside ``cdl train``: the message that says how to
    collect a dataset first."""
    model_defaults: Callable[[str, str | None], dict[str, Any]] = _no_model_defaults
    """``model_defaults(method, variant)``: overrides of the method's ``Config`` defaults (the
    paper's settings for this family)."""
    prediction_protocol: Callable[[VariableSpec], PredictionProtocol] = in_distribution_protocol
    """The k-step prediction protocol (ID and OOD) of :mod:`cdl.eval.prediction`."""
    prediction_unit: str = ""
    """How reports name the prediction metric (``"mean accuracy of the colors"``); default: the
    metric's name."""
    ood_note: str = "in-distribution only"
    """How reports describe the OOD start states."""
    cmi_bound: bool = False
    """Whether :func:`cdl.eval.oracle.cmi_upper_bound` supports this family."""
    paper_steps: int | None = None
    """The paper's training updates (the ``paper`` budget of ``cdl reproduce``)."""
    standard_steps: int = 2_500
    """Training updates of the ``standard`` budget of ``cdl reproduce``."""
    standard_transitions: int | None = None
    """Transitions per dataset of the ``standard`` budget (None: ``default_transitions``)."""
    paper_transitions: int | None = None
    """Transitions per dataset of the ``paper`` budget (None: ``default_transitions``)."""
    collect_dataset: Callable[[str, int, int], None] | None = None
    """``collect_dataset(out_dir, transitions, seed)``: how ``cdl reproduce`` collects a grid's
    dataset for a family whose data come from outside ``cdl train`` (``requires_data``;
    manipulation: robosuite worker processes). None: the family's env and default policy."""
    paper_results: Mapping[tuple[str | None, str], PaperMetrics] = dataclasses.field(
        default_factory=dict
    )
    """``{(variant, method): {metric: (mean, std)}}``: the paper's graph results (App. Table 4
    at the best-F1 threshold; Table 1 is its accuracy row)."""
    paper_prediction: Mapping[tuple[str | None, str], Mapping[str, float]] = dataclasses.field(
        default_factory=dict
    )
    """``{(variant, method): {"ID": value, "OOD": value}}``: the paper's 1-step prediction."""
    gym_id: str | None = None
    """The gymnasium id registered for this family (``"cdl/Chemical-v0"``), if any."""
    simulator: Callable[[Any, int, int], Any] | None = None
    """``simulator(env, num_envs, seed)``: ``num_envs`` copies of ``env``'s mechanism with
    ``set_state`` and ``set_goal``, for the true-simulator planner
    (:class:`cdl.plan.SimulatorPlanner`); ``None`` where the family has none."""
    planner: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """The paper's CEM settings (Table 10): :class:`cdl.plan.CEMConfig` fields."""
    tasks: Mapping[str, TaskSpec] = dataclasses.field(default_factory=dict)
    """The family's downstream tasks by name (:mod:`cdl.tasks`)."""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        if not callable(self.make):
            raise TypeError(f"make must be callable, got {type(self.make).__name__}")
        if self.default_transitions < 2:
            raise ValueError(f"default_transitions must be >= 2, got {self.default_transitions}")

    @property
    def heading(self) -> str:
        return self.title or self.name.capitalize()

    def env_arguments(self, config: Any) -> dict[str, Any]:
        """The env's keyword arguments of a training config: its :attr:`config_fields`, then its
        ``env_kwargs``."""
        base = {name: getattr(config, name) for name in self.config_fields}
        return {**base, **dict(config.env_kwargs)}

    def variant(self, kwargs: Mapping[str, Any]) -> str | None:
        """The variant that ``kwargs`` select (``None`` for a family without variants)."""
        if self.variant_argument is None:
            return None
        value = kwargs.get(self.variant_argument)
        return value if isinstance(value, str) else None

    def describe(self, kwargs: Mapping[str, Any]) -> str:
        """:attr:`label` of one configuration."""
        return self.label(kwargs) if self.label is not None else self.name

    def variant_title(self, variant: str | None) -> str:
        """Report heading of one variant (``"Chemical (collider)"``)."""
        return f"{self.heading} ({variant})" if variant is not None else self.heading

    def build(
        self,
        num_envs: int,
        seed: int,
        kwargs: Mapping[str, Any],
        params: Mapping[str, npt.NDArray[Any]] | None = None,
    ) -> Any:
        """The env: rebuilt from ``params`` where given (and the family can), else made anew."""
        if params is not None and self.rebuild is not None:
            return self.rebuild(params, num_envs, seed, dict(kwargs))
        return self.make(num_envs, seed, **kwargs)


_FAMILIES: dict[str, EnvFamily] = {}


def register_family(family: EnvFamily, *, replace: bool = False) -> EnvFamily:
    """Add ``family`` to the registry (and its :attr:`~EnvFamily.gym_id`, if any, is the
    caller's to register with gymnasium). A second family of the same name is an error unless
    ``replace``."""
    if not isinstance(family, EnvFamily):
        raise TypeError(f"family must be an EnvFamily, got {type(family).__name__}")
    if family.name in _FAMILIES and _FAMILIES[family.name] is not family and not replace:
        raise ValueError(f"an environment family named {family.name!r} is already registered")
    _FAMILIES[family.name] = family
    return family


def unregister_family(name: str) -> None:
    """Remove the family ``name`` (for tests and interactive work)."""
    _FAMILIES.pop(name, None)


def get_family(name: str) -> EnvFamily:
    """The registered family ``name``; ``ValueError`` naming the known ones otherwise."""
    family = _FAMILIES.get(name) if isinstance(name, str) else None
    if family is None:
        raise ValueError(f"env must be one of {sorted(_FAMILIES)}, got {name!r}")
    return family


def families() -> dict[str, EnvFamily]:
    """The registered families by name (a copy)."""
    return dict(_FAMILIES)


def load_params(path: Any) -> dict[str, npt.NDArray[Any]]:
    """The arrays of an ``env_params.npz`` file."""
    with np.load(path) as data:
        return {k: data[k] for k in data.files}
