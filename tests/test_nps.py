"""NPS (Neural Production Systems): construction, local parent selection, the switch case that a
single-parent global graph cannot express, graph scores, persistence and exact resume."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cdl.cli import main as cli_main
from cdl.envs.chemical.env import chemical_variables
from cdl.models import METHODS, NPS, DynamicsModel, NPSConfig
from cdl.models.predictor import num_parameters
from cdl.spec import ActionSpec, Variable, VariableSpec
from cdl.train import TrainConfig, load_run, train


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


SMALL = {"feature_fc_dims": (32, 32), "rule_fc_dims": (32,), "num_rules": 2}

# The switch: x1 in {0 (off), 1, 2, 3}, off with probability 1/2; x2 uniform in {0 .. 3}; y' = x1
# when x1 is on, else x2. Every variable but y is redrawn i.i.d. each step.
K = 4
SWITCH_SPEC = VariableSpec(
    [
        Variable("x1", "categorical", K),
        Variable("x2", "categorical", K),
        Variable("y", "categorical", K),
    ],
    ActionSpec("discrete", 2),
)


def _switch_data(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` one-step segments ``obs [n, 2, 3]``, ``actions [n, 1]`` (the action does nothing)."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, 2, 3), np.float32)
    for t in range(2):
        on = rng.random(n) < 0.5
        obs[:, t, 0] = np.where(on, rng.integers(1, K, n), 0)
        obs[:, t, 1] = rng.integers(0, K, n)
    obs[:, 0, 2] = rng.integers(0, K, n)
    obs[:, 1, 2] = np.where(obs[:, 0, 0] != 0, obs[:, 0, 0], obs[:, 0, 1])
    return torch.from_numpy(obs), torch.from_numpy(rng.integers(0, 2, (n, 1)))


def _best_single_parent_accuracy(obs: torch.Tensor, actions: torch.Tensor) -> float:
    """The highest accuracy on ``y'`` of ANY predictor that reads y and one fixed other input
    (x1, x2 or the action): per (y, parent) value the most frequent y', scored on the same data
    (in-sample, so an upper bound for every global graph in which y has one parent)."""
    target = obs[:, 1, 2].long().numpy()
    own = obs[:, 0, 2].long().numpy()
    best = 0.0
    for parent in (obs[:, 0, 0].long().numpy(), obs[:, 0, 1].long().numpy(), actions[:, 0].numpy()):
        key = own * K + parent
        counts = np.zeros((K * K, K))
        np.add.at(counts, (key, target), 1)
        best = max(best, counts.max(axis=1).sum() / len(target))
    return best


def _train_switch(seed: int = 0, steps: int = 100) -> NPS:
    torch.manual_seed(seed)
    model = NPS(SWITCH_SPEC, NPSConfig(**SMALL))
    obs, actions = _switch_data(20_000, seed=0)
    rng = np.random.default_rng(1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    model.train()
    for step in range(steps):
        i = torch.from_numpy(rng.integers(0, len(obs), 64))
        loss, info = model.loss(obs[i], actions[i], step)
        assert math.isfinite(float(loss.detach())) and "nll" in info
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return model


# ---------------------------------------------------------------------------------------------


def test_registered_with_the_release_sizes() -> None:
    assert METHODS["nps"] is NPS and NPS.name == "nps"
    for env in ("chemical", "physical", "manipulation"):  # no family overrides: the release's
        assert NPSConfig.for_env(env) == NPSConfig()
    cfg = NPSConfig()
    assert (cfg.num_rules, cfg.rule_embed_dim, cfg.rule_selector_dim, cfg.cond_selector_dim) == (
        4,
        32,
        32,
        32,
    )
    assert cfg.feature_fc_dims == (64, 64) and cfg.rule_fc_dims == (64, 64)
    # Chemical, 10 objects: 10 colors (one-hot 5) and 20 positions, 50 actions, out_dim 5.
    d, f, r = 30, 64, 4
    features = 10 * (5 * 64 + 64) + 20 * (64 + 64) + d * (64 * 64 + 64)
    action = 50 * 64 + 64 + 64 * 64 + 64
    selectors = r * 32 + d * (f * 32 + 32) + r * (32 * 32 + 32)  # rules: embeddings, q, k
    selectors += d * (f * 32 + 32) + (d + 1) * (f * 32 + 32)  # parents: q, k
    rules = r * (2 * f * 64 + 64) + r * (64 * 64 + 64) + r * d * (64 * 5 + 5)
    model = NPS(chemical_variables(10, 5), cfg)
    assert num_parameters(model) == features + action + selectors + rules


def test_nps_learns_the_state_dependent_switch_no_single_parent_graph_can() -> None:
    """y' = x1 when x1 is on, else x2: NPS reads x1 or x2 depending on the state and predicts y'
    (nearly) exactly; any model whose graph gives y one fixed parent besides itself is capped at
    1/2 + 1/2 * 1/4 = 0.625 (it sees the other source only by chance)."""
    model = _train_switch()
    obs, actions = _switch_data(2000, seed=7)
    pred = model.predict(obs[:, 0], actions[:, 0])
    accuracy = float((pred[:, 2] == obs[:, 1, 2]).float().mean())
    bound = _best_single_parent_accuracy(obs, actions)
    # The bound's expectation is 0.625; its standard error on 2000 samples is 0.011.
    assert abs(bound - 0.625) < 0.05
    assert accuracy >= 0.95 > bound + 0.25
    # The parent of y is x1 whenever x1 is on (nothing else predicts y' then), and x2 is read in
    # a large share of the off states: the dependency is local, both are frequent parents.
    _, parents = model.selections(obs[:, 0], actions[:, 0])
    on = obs[:, 0, 0] != 0
    assert float((parents[on, 2] == 0).float().mean()) >= 0.95
    freq = model.parent_frequency(obs[:, 0], actions[:, 0])
    np.testing.assert_allclose(freq.sum(axis=1), 1.0)
    assert freq[2, 0] >= 0.45 and freq[2, 1] >= 0.2 and freq[2, 3] == 0.0
    model.on_eval(obs[:, 0], actions[:, 0], obs[:, 1], 0)
    graph = model.causal_graph()
    assert graph is not None and graph[2, 0] and graph[2, 1] and not graph[2, 3]


def test_graph_scores_are_the_moving_average_of_selection_frequencies() -> None:
    torch.manual_seed(0)
    model = NPS(SWITCH_SPEC, NPSConfig(**SMALL, ema_discount=0.75))
    scores = model.graph_scores()
    np.testing.assert_array_equal(scores, np.eye(3, 4))  # before any evaluation
    obs_a, act_a = _switch_data(300, seed=1)
    obs_b, act_b = _switch_data(300, seed=2)
    info = model.on_eval(obs_a[:, 0], act_a[:, 0], obs_a[:, 1], 10)
    assert 1 <= info["rules_used"] <= 2
    fa = model.parent_frequency(obs_a[:, 0], act_a[:, 0])
    model.on_eval(obs_b[:, 0], act_b[:, 0], obs_b[:, 1], 20)
    fb = model.parent_frequency(obs_b[:, 0], act_b[:, 0])
    expected = 0.75 * fa + 0.25 * fb
    expected[np.arange(3), np.arange(3)] = 1.0
    np.testing.assert_allclose(model.graph_scores(), expected, rtol=1e-12)
    assert model.threshold == 0.1 and model.graph_scores().shape == (3, 4)


def test_training_samples_selections_and_passes_them_a_gradient() -> None:
    """Training draws straight-through Gumbel selections (different across draws, gradients to
    both selectors); inference takes the argmax (deterministic)."""
    torch.manual_seed(0)
    model = NPS(SWITCH_SPEC, NPSConfig(**SMALL))
    obs, actions = _switch_data(256, seed=3)
    groups = model.encoder.encode(obs[:, 0], actions[:, 0])
    a, b = model.network(groups, True), model.network(groups, True)
    assert not torch.equal(a, b)
    torch.testing.assert_close(model.network(groups, None), model.network(groups, None))
    loss, _ = model.loss(obs, actions, 0)
    loss.backward()
    for p in (model.cond_selector.query_w, model.cond_selector.key_w, model.rule_selector.key_w):
        assert p.grad is not None and float(p.grad.abs().sum()) > 0


def test_continuous_variables_residual_heads_and_continuous_actions() -> None:
    spec = VariableSpec(
        [Variable("eef_x", "continuous"), Variable("mkr1_x", "continuous")],
        ActionSpec("continuous", 4, -1.0, 1.0),
    )
    model = NPS(spec, NPSConfig(**SMALL, residual=True))
    obs = torch.randn(5, 3, 2) * 0.1
    actions = torch.rand(5, 2, 4) * 2 - 1
    loss, _ = model.loss(obs, actions, 0)
    loss.backward()
    assert model.predict(obs[:, 0], actions[:, 0]).shape == (5, 2)
    assert model.rollout(obs[:, 0], actions).shape == (5, 2, 2)


def test_save_load_round_trip_keeps_predictions_and_graph(tmp_path: Path) -> None:
    model = _train_switch(steps=5)
    obs, actions = _switch_data(64, seed=4)
    model.on_eval(obs[:, 0], actions[:, 0], obs[:, 1], 0)
    model.save(tmp_path / "m")
    loaded = DynamicsModel.load(tmp_path / "m")
    assert type(loaded) is NPS and loaded.config == model.config
    o, a, n = obs[:, 0], actions[:, 0], obs[:, 1]
    torch.testing.assert_close(loaded.log_prob(o, a, n), model.log_prob(o, a, n))
    np.testing.assert_array_equal(loaded.graph_scores(), model.graph_scores())


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"num_rules": 0}, "num_rules"),
        ({"num_rules": True}, "num_rules"),
        ({"rule_embed_dim": 0}, "rule_embed_dim"),
        ({"cond_selector_dim": -2}, "cond_selector_dim"),
        ({"feature_fc_dims": ()}, "feature_fc_dims"),
        ({"feature_fc_dims": (64, 0)}, "feature_fc_dims"),
        ({"rule_fc_dims": (0,)}, "rule_fc_dims"),
        ({"threshold": 1.0}, "threshold"),
        ({"ema_discount": 1.0}, "ema_discount"),
        ({"std_range": (0.1, 0.01)}, "std_range"),
    ],
)
def test_invalid_config_names_the_field(fields, match) -> None:
    with pytest.raises(ValueError, match=match):
        NPS(SWITCH_SPEC, NPSConfig(**fields))


def test_cdl_train_refuses_a_bad_nps_config_in_one_line(tmp_path: Path, capsys) -> None:
    argv = [
        "train", "--method", "nps", "--model-arg", "num_rules=0", "--num-objects", "2",
        "--num-transitions", "100", "--steps", "1", "--out", str(tmp_path / "run"),
        "--no-progress",
    ]  # fmt: skip
    assert cli_main(argv) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "num_rules must be an integer >= 1" in err[0]
    assert not (tmp_path / "run").exists()


class _Interrupt(Exception):
    pass


def _train_config(out: Path) -> TrainConfig:
    return TrainConfig(
        method="nps",
        num_objects=2,
        num_transitions=1000,
        steps=40,
        batch_size=16,
        eval_every=3,
        eval_batch=16,
        log_every=5,
        checkpoint_every=10,
        out=str(out),
        progress=False,
        model={"feature_fc_dims": [8, 8], "rule_fc_dims": [8], "num_rules": 2},
    )


def test_interrupted_and_resumed_nps_run_equals_uninterrupted(tmp_path: Path) -> None:
    reference = train(_train_config(tmp_path / "a")).model

    def stop(step: int, model: DynamicsModel, info: dict[str, float]) -> None:
        if step == 27:
            raise _Interrupt

    config = _train_config(tmp_path / "b")
    with pytest.raises(_Interrupt):
        train(config, callback=stop)
    assert (tmp_path / "b" / "checkpoint").read_text() == "step-000000020"
    resumed = train(config, resume=True).model
    for (name, a), (_, b) in zip(
        reference.state_dict().items(), resumed.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    assert int(resumed.num_evals) == 40 // 3  # type: ignore[arg-type]
    result_a = json.loads((tmp_path / "a" / "result.json").read_text())
    result_b = json.loads((tmp_path / "b" / "result.json").read_text())
    assert result_a["scores"] == result_b["scores"] and result_b["method"] == "nps"
    loaded = load_run(tmp_path / "b")
    assert isinstance(loaded, NPS)
    np.testing.assert_array_equal(loaded.graph_scores(), resumed.graph_scores())
    assert (tmp_path / "b" / "graph.png").exists()


def test_reproduce_runs_nps_and_reports_table_3(tmp_path: Path, capsys) -> None:
    """``cdl reproduce chemical --methods cdl nps``: both train on the one dataset, the report
    has App. B's Table 3 with the paper's numbers beside ours and NPS's selection heatmap."""
    from cdl.reproduce import Budget, reproduce

    budget = Budget(steps=10, num_transitions=600, seeds=1, num_starts=50, horizon=2, num_objects=2)
    kwargs = {"methods": ("cdl", "nps"), "graphs": ("collider",), "serial": True}
    text = reproduce("chemical", tmp_path, budget, **kwargs).read_text()
    assert "2 runs in the grid, 0 already finished" in capsys.readouterr().out
    assert "Table 3 (App. B)" in text and "| NPS |" in text
    rows = [line for line in text.splitlines() if line.startswith(("| in-distribution", "| OOD"))]
    assert len(rows) == 2
    assert rows[0].endswith("| 97.3 | 88.0 |") and rows[1].endswith("| 97.3 | 35.7 |")
    result = json.loads((tmp_path / "runs/collider/nps/seed0/result.json").read_text())
    assert np.asarray(result["scores"]).shape == (6, 7) and result["threshold"] == 0.1
    assert (
        "graph" in result["evaluation"] and (tmp_path / "figures/graph-collider-nps.png").exists()
    )
    configs = [
        json.loads((tmp_path / f"runs/collider/{m}/seed0/train_config.json").read_text())
        for m in ("cdl", "nps")
    ]
    assert configs[0]["data"] == configs[1]["data"]
