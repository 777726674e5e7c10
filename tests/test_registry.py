"""The environment registry: a new family, defined and registered in this file alone, trains,
evaluates and reproduces through the public entry points."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from cdl.envs import EnvFamily, PredictionProtocol, get_family, register_family, unregister_family
from cdl.spec import ActionSpec, Variable, VariableSpec


class LeverEnv:
    """``num_envs`` copies of a three-variable system: the action sets ``lever``, the ``light``
    copies the lever's last value, ``noise`` is redrawn from ``N(0, 0.005^2)`` every step.
    Episodes last ``episode_length`` steps; NEXT_STEP autoreset (the step after an episode's end
    only resets)."""

    def __init__(self, num_envs: int = 1, seed: int = 0, episode_length: int = 10) -> None:
        self.num_envs = num_envs
        self.episode_length = episode_length
        self.variables = VariableSpec(
            [
                Variable("lever", "categorical", 3),
                Variable("light", "categorical", 3),
                Variable("noise", "continuous"),
            ],
            ActionSpec("discrete", 3),
        )
        self._rng = np.random.default_rng(seed)
        self._state = np.zeros((num_envs, 3), dtype=np.float32)
        self._t = np.zeros(num_envs, dtype=np.int64)
        self._ended = np.zeros(num_envs, dtype=bool)

    def _fresh(self, rows: npt.NDArray[np.bool_]) -> None:
        n = int(rows.sum())
        self._state[rows, :2] = self._rng.integers(0, 3, (n, 2))
        self._state[rows, 2] = self._rng.normal(0.0, 0.005, n)
        self._t[rows] = 0

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[Any, dict]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._fresh(np.ones(self.num_envs, dtype=bool))
        self._ended[:] = False
        return self._state.copy(), {}

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict]:
        actions = np.asarray(actions, dtype=np.int64)
        run = ~self._ended
        nxt = self._state.copy()
        nxt[:, 0] = actions
        nxt[:, 1] = self._state[:, 0]
        nxt[:, 2] = self._rng.normal(0.0, 0.005, self.num_envs)
        self._state[run] = nxt[run]
        self._t[run] += 1
        self._fresh(self._ended)
        truncated = run & (self._t >= self.episode_length)
        self._ended = truncated.copy()
        zeros = np.zeros(self.num_envs, dtype=bool)
        return self._state.copy(), np.zeros(self.num_envs), zeros, truncated, {}

    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        graph = np.eye(3, 4, dtype=bool)
        graph[0, 3] = graph[1, 0] = True
        return graph


def _small_models(method: str, variant: str | None) -> dict[str, Any]:
    if method == "cdl":
        return {"feature_dim": 16, "predictor_hidden": (16,), "threshold": 0.05}
    if method == "mlp":
        return {"hidden": (32,)}
    return {}


LEVER = EnvFamily(
    name="lever",
    make=lambda num_envs, seed, **kwargs: LeverEnv(num_envs, seed, **kwargs),
    title="Lever",
    default_transitions=3000,
    model_defaults=_small_models,
    prediction_protocol=lambda spec: PredictionProtocol((0, 1), "accuracy", (2,), (1.0,), 1.0),
    ood_note="OOD start states replace the noise by N(0, sigma^2) draws",
    paper_steps=100_000,
    standard_steps=300,
)


@pytest.fixture
def lever() -> Iterator[EnvFamily]:
    register_family(LEVER)
    yield LEVER
    unregister_family("lever")


def test_a_registered_family_trains_and_evaluates(lever: EnvFamily, tmp_path: Path) -> None:
    from cdl.cli import main
    from cdl.eval.runs import evaluate
    from cdl.models import CDLConfig
    from cdl.train import TrainConfig, load_run, train

    assert get_family("lever") is lever
    assert CDLConfig.for_env("lever").feature_dim == 16
    config = TrainConfig(
        env="lever", out=str(tmp_path / "run"), steps=300, batch_size=64, lr=3e-3,
        lr_schedule="cosine", eval_every=5, eval_batch=128, model={"ema_discount": 0.9},
        collect_envs=8, progress=False,
    )  # fmt: skip
    result = train(config)
    summary = result.summary
    assert summary["env"] == "lever"
    assert summary["ground_truth"] == LeverEnv().ground_truth_graph().tolist()
    # The lever system is simple enough for CDL to find its graph exactly in 300 updates.
    assert summary["metrics"]["accuracy"] == 1.0, summary["scores"]
    assert summary["partition"]["controllable"] == [0, 1]
    assert summary["partition"]["action_irrelevant"] == [2]
    assert load_run(tmp_path / "run").causal_graph().tolist() == summary["graph"]
    evaluation = evaluate(tmp_path / "run", num_starts=200, horizon=2)
    assert evaluation["prediction"]["protocol"]["perturbed"] == [2]
    # The learned model ignores the noise, so its prediction of lever and light is as good on
    # OOD states; the action sets the lever exactly and the light copies it.
    ood = evaluation["prediction"]["ood"]["1"]["accuracy"][0]
    assert ood == pytest.approx(evaluation["prediction"]["id"]["accuracy"][0]) and ood > 0.99
    # The CLI builds the same run from the registry too.
    argv = ["train", "--env", "lever", "--steps", "5", "--num-transitions", "200"]
    assert main([*argv, "--out", str(tmp_path / "cli"), "--no-progress"]) == 0
    assert json.loads((tmp_path / "cli" / "result.json").read_text())["steps"] == 5


def test_a_registered_family_reproduces(lever: EnvFamily, tmp_path: Path) -> None:
    from cdl.reproduce import Budget, grid_jobs, reproduce

    budget = Budget.for_env("lever", "quick", steps=40, num_transitions=400, num_starts=50)
    jobs = grid_jobs("lever", tmp_path, budget, methods=("cdl", "mlp"))
    assert [(j.graph, j.method) for j in jobs] == [(None, "cdl"), (None, "mlp")]
    report = reproduce("lever", tmp_path, budget, methods=("cdl", "mlp"), serial=True)
    text = report.read_text()
    assert "Evaluated runs: 2 of 2." in text and "| Lever | " in text
    assert "replace the noise by N(0, sigma^2) draws" in text
    assert (tmp_path / "figures" / "graph-lever-cdl.png").stat().st_size > 1000


def test_registry_errors_name_the_problem(lever: EnvFamily) -> None:
    from cdl.reproduce import Budget
    from cdl.train import TrainConfig

    with pytest.raises(ValueError, match="already registered"):
        register_family(EnvFamily(name="lever", make=LeverEnv))
    with pytest.raises(ValueError, match=r"env must be one of \[.*'lever'"):
        get_family("levers")
    with pytest.raises(ValueError, match="env must be one of"):
        TrainConfig(env="levers").validate()
    with pytest.raises(TypeError, match="make must be callable"):
        EnvFamily(name="x", make=3)  # type: ignore[arg-type]
    plain = register_family(EnvFamily(name="plain", make=LeverEnv))
    try:
        with pytest.raises(ValueError, match="no reproduction grid"):
            Budget.for_env("plain")
        # A family without a protocol of its own: every variable, in distribution.
        spec = LeverEnv().variables
        expected = PredictionProtocol((0, 1, 2), "log_likelihood")
        assert plain.prediction_protocol(spec) == expected
    finally:
        unregister_family("plain")


def test_the_docs_example_of_a_new_environment_runs() -> None:
    """The Python block of docs/envs.md's "Adding an environment" section, as written."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "envs.md").read_text()
    section = text.split("## Adding an environment", 1)[1].split("\n## ", 1)[0]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    scope: dict[str, Any] = {}
    try:
        exec(compile(code, "docs/envs.md", "exec"), scope)
    finally:
        unregister_family("switch")
    summary = scope["result"].summary
    assert summary["partition"]["controllable"] == [0, 1]
    assert summary["partition"]["action_irrelevant"] == [2]
