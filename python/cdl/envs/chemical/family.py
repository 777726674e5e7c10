"""The chemical family's record in the environment registry: the paper's settings for it."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy.typing as npt

from cdl.envs.chemical.env import ChemicalEnv
from cdl.envs.registry import EnvFamily, PaperMetrics, PredictionProtocol, TaskSpec
from cdl.spec import VariableSpec

__all__ = ["FAMILY", "PAPER_THRESHOLDS"]

PAPER_THRESHOLDS: dict[str, float] = {"collider": 0.02, "chain": 0.05, "full": 0.01}
"""CDL's CMI thresholds epsilon by graph (App. C.2, Table 4); other graphs use collider's."""

STRUCTURAL = ("num_objects", "num_colors", "graph")
"""Arguments that the stored parameters fix (a rebuilt env takes them from there)."""


def _make(num_envs: int, seed: int, **kwargs: Any) -> ChemicalEnv:
    return ChemicalEnv(num_envs=num_envs, seed=seed, **kwargs)


def _rebuild(
    params: Mapping[str, npt.NDArray[Any]], num_envs: int, seed: int, kwargs: dict[str, Any]
) -> ChemicalEnv:
    rest = {k: v for k, v in kwargs.items() if k not in STRUCTURAL}
    return ChemicalEnv.from_params(dict(params), num_envs=num_envs, seed=seed, **rest)


def _simulator(env: ChemicalEnv, num_envs: int, seed: int) -> ChemicalEnv:
    """``num_envs`` copies of ``env``'s mechanism (its CPTs and position noise)."""
    return ChemicalEnv.from_params(
        env.export_params(),
        num_envs=num_envs,
        seed=seed,
        position_std=env.position_std,
        episode_length=env.episode_length,
        copy=False,
    )


def _label(kwargs: Mapping[str, Any]) -> str:
    return f"chemical {kwargs.get('graph', 'collider')}{kwargs.get('num_objects', 10)}"


def _model_defaults(method: str, graph: str | None) -> dict[str, Any]:
    """The paper's chemical settings are the models' own defaults, but for CDL's threshold."""
    if method == "cdl":
        key = graph if graph in PAPER_THRESHOLDS else "collider"
        return {"threshold": PAPER_THRESHOLDS[key]}
    return {}


def _protocol(spec: VariableSpec) -> PredictionProtocol:
    """Positions perturbed, colors scored by accuracy, sigma in {1, 10, 100, 1000}; the 1-step
    figure uses sigma = 1000."""
    d = len(spec)
    perturbed = tuple(i for i in range(d) if not spec[i].is_categorical)
    scored = tuple(i for i in range(d) if spec[i].is_categorical)
    return PredictionProtocol(scored, "accuracy", perturbed, (1.0, 10.0, 100.0, 1000.0), 1000.0)


def _metrics(*rows: tuple[float, float]) -> PaperMetrics:
    keys = ("accuracy", "recall", "precision", "f1", "roc_auc")
    return dict(zip(keys, rows, strict=True))


PAPER_RESULTS: dict[tuple[str | None, str], PaperMetrics] = {
    # App. Table 4 (mean, std over 3 seeds) at the best-F1 threshold: accuracy, recall,
    # precision, F1, ROC AUC.
    ("collider", "cdl"): _metrics((1.0, 0.0), (1.0, 0.0), (1.0, 0.0), (1.0, 0.0), (1.0, 0.0)),
    ("collider", "reg"): _metrics(
        (0.994, 0.004), (0.891, 0.086), (0.993, 0.010), (0.937, 0.046), (0.932, 0.042)
    ),
    ("chain", "cdl"): _metrics(
        (1.000, 0.001), (0.992, 0.012), (1.000, 0.000), (0.996, 0.006), (0.996, 0.006)
    ),
    ("chain", "reg"): _metrics(
        (0.997, 0.001), (0.942, 0.012), (0.991, 0.012), (0.966, 0.006), (0.990, 0.009)
    ),
    ("full", "cdl"): _metrics(
        (0.991, 0.001), (0.917, 0.016), (0.968, 0.016), (0.941, 0.009), (0.958, 0.008)
    ),
    ("full", "reg"): _metrics(
        (0.977, 0.004), (0.794, 0.006), (0.917, 0.051), (0.850, 0.019), (0.956, 0.008)
    ),
}


def _match_reward(env: Any) -> tuple[tuple[int, ...], Any]:
    """Match in torch: the count of colors (variables ``3 i``) equal to their goal."""

    def reward(colors: Any, goal: Any) -> Any:
        return (colors.long() == goal.long()).sum(dim=1).float()

    return tuple(range(0, 3 * env.num_objects, 3)), reward


MATCH = TaskSpec(
    name="match",
    description="Match (App. D.4): r_t = the number of objects whose color equals its goal color",
    reward_scale=lambda env: float(env.num_objects),
    goal_classes=lambda env: (env.num_colors,) * env.num_objects,
    reward_hidden=(64, 64),
    # OOD episodes: positions from N(0, 1000^2), the far end of the prediction evaluation.
    ood_reset={"ood_position_std": 1000.0},
    paper_updates={"collider": 300_000, "chain": 1_000_000, "full": 1_000_000},
    true_reward=_match_reward,
)

FAMILY = EnvFamily(
    name="chemical",
    make=_make,
    config_fields=STRUCTURAL,
    variant_argument="graph",
    variants=("collider", "chain", "full"),
    label=_label,
    rebuild=_rebuild,
    default_policy="random",
    default_transitions=100_000,
    model_defaults=_model_defaults,
    prediction_protocol=_protocol,
    prediction_unit="mean accuracy of the colors",
    ood_note="OOD start states replace the positions by N(0, sigma^2) draws and only the "
    "colors are scored",
    cmi_bound=True,
    paper_steps=500_000,
    standard_steps=2_500,
    paper_results=PAPER_RESULTS,
    # Sec. 4.3 text: chemical collider 1-step prediction accuracy of CDL on ID and OOD states.
    # App. B, Table 3: NPS on the same states.
    paper_prediction={
        ("collider", "cdl"): {"ID": 0.973, "OOD": 0.973},
        ("collider", "nps"): {"ID": 0.880, "OOD": 0.357},
    },
    gym_id="cdl/Chemical-v0",
    simulator=_simulator,
    # Table 10: L = 3, J = 64, K = 32, N = 5; exploration probability 0.2.
    planner={"horizon": 3, "candidates": 64, "elites": 32, "iterations": 5, "random_prob": 0.2},
    tasks={"match": MATCH},
)
